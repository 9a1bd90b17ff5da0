"""The live view: a running env's frames streamed to the viewer page (server-sent events).

`view(core, "127.0.0.1:8765")` (or `view=True` / `view=PORT` on `make_env` /
`make_torchrl_env`, `marl-drive run --view`) serves the viewer beside the env and taps the
core (`tap.CoreTap`): when a scene episode starts, the page gets its map and routes; after
each step, one frame of scene 0 (at most `max_fps` per second of wall time: the env does not
wait for the page). With no page attached a step does no more than the tap's wrapper call
and one check; a page that connects mid-episode gets the episode's start and the frames
from then on, and keeps what it has received to scrub back through.
"""

from __future__ import annotations

import json
import queue
import threading
from collections import deque
from time import perf_counter

import numpy as np

from ..constants import EVENTS
from . import schema
from .tap import CoreTap

DEFAULT_PORT = 8765


def _sse(event: str, data) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def _round(a, digits: int) -> list:
    return np.round(np.asarray(a, np.float64), digits).tolist()


class LiveView(CoreTap):
    """Streams scene `scene` of `core` to every attached page; `url` once served (`view`)."""

    def __init__(self, core, scene: int = 0, max_fps: float = 30.0, backlog: int = 5000):
        if not 0 <= scene < core.num_envs:
            raise ValueError(f"view: scene must be in 0..{core.num_envs - 1}, got {scene!r}")
        self.scene, self.min_interval = scene, 1.0 / max_fps
        self.server = None
        self._lock = threading.Lock()
        self._clients: list[queue.Queue] = []
        self._start: bytes | None = None  # the current episode's "episode" message
        self._frames: deque[bytes] = deque(maxlen=backlog)  # this episode's frames sent so far
        self._last = -np.inf
        super().__init__(core)
        core.live = self

    @property
    def url(self) -> str | None:
        return self.server.url if self.server is not None else None

    # -- the tap ---------------------------------------------------------------------------
    def _started(self, scenes) -> None:
        if self.scene not in scenes:
            return
        core, k = self.core, self.scene
        static = self._static[k]
        meta = {
            "format": schema.FORMAT,
            "version": schema.VERSION,
            "scenario": core.source.name,
            "scene": k,
            "num_envs": core.num_envs,
            "n_agents": core.n_agents,
            "seed": core.episode_seed,
            "dt": core.dt,
            "action": core.config.action,
            "events": list(EVENTS),
            "kinds": list(schema.KINDS),
            "tls": static["_tls"],
            "routes": static["_routes"],
        }
        fields = {name: np.asarray(a).tolist() for name, a in static.items() if not name.startswith("_")}
        message = _sse("episode", {"meta": meta, "fields": fields})
        with self._lock:
            self._start = message
            self._frames.clear()
            self._send(message)

    def _frame(self, out, actions, scenes) -> None:
        if self.scene not in scenes:  # frames are kept while no page is attached: a page that
            return  # attaches later gets the episode so far (the stream's backlog), its first frame too
        now = perf_counter()
        if actions is not None and now - self._last < self.min_interval:
            return
        self._last = now
        time, cols, lights, ego = self._columns(out, actions)
        veh, mine = self._scene_part(self.scene, cols, ego)
        x, y, heading, length, width, _speed, kind, slot, _ids = veh
        message = _sse(
            "frame",
            {
                "time": round(float(time), 3),
                "x": _round(x, 2),
                "y": _round(y, 2),
                "heading": _round(heading, 3),
                "length": _round(length, 2),
                "width": _round(width, 2),
                "kind": kind.tolist(),
                "slot": slot.tolist(),
                "tl": lights[self.scene].tolist(),
                "events": mine[2].astype(int).tolist(),
                "route": mine[9].tolist(),
                "reward": _round(mine[1], 4),
            },
        )
        with self._lock:
            self._frames.append(message)
            self._send(message)

    def _closing(self) -> None:
        with self._lock:
            self._send(_sse("closed", {}))
            for q in self._clients:
                q.put(None)
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()

    def _send(self, message: bytes) -> None:
        for q in self._clients:
            try:
                q.put_nowait(message)
            except queue.Full:  # a page that does not keep up misses frames
                pass

    # -- the server side -----------------------------------------------------------------
    def stream(self, handler) -> None:
        """Answer GET /api/live: this episode so far, then every new message, until the page
        goes or the env closes (runs in the request's server thread)."""
        q: queue.Queue = queue.Queue(maxsize=2000)
        with self._lock:
            backlog = ([self._start] if self._start else []) + list(self._frames)
            self._clients.append(q)
        handler.close_connection = True
        try:
            handler.send_response(200)
            handler.send_header("Content-Type", "text/event-stream")
            handler.send_header("Cache-Control", "no-store")
            handler.send_header("Connection", "close")
            handler.end_headers()
            for message in backlog:
                handler.wfile.write(message)
            handler.wfile.flush()
            while True:
                try:
                    message = q.get(timeout=10.0)
                except queue.Empty:
                    message = b": keep-alive\n\n"
                if message is None:
                    break
                handler.wfile.write(message)
                handler.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass  # the page went away
        finally:
            with self._lock:
                self._clients.remove(q)


def parse_address(view) -> tuple[str, int]:
    """`view=True` -> 127.0.0.1:8765; an int -> that port; "HOST:PORT" -> both."""
    if view is True:
        return "127.0.0.1", DEFAULT_PORT
    if isinstance(view, (int, np.integer)) and not isinstance(view, bool):
        return "127.0.0.1", int(view)
    if isinstance(view, str) and ":" in view:
        host, _, port = view.rpartition(":")
        if port.isdigit():
            return host.strip("[]") or "127.0.0.1", int(port)
    raise ValueError(
        f"view={view!r}: give True (127.0.0.1:{DEFAULT_PORT}), a port number (0: any free one) or 'HOST:PORT'"
    )


def view(core, address=True, scene: int = 0) -> LiveView:
    """Serve the live view of `core` at `address` (see `parse_address`) in a background
    thread; returns the tap (its `url`; also `core.live`). Closing the env stops it."""
    from .server import ViewerServer, start

    if getattr(core, "live", None) is not None:
        raise ValueError(f"this environment already has a live view at {core.live.url}")
    host, port = parse_address(address)
    try:
        server = ViewerServer(None, host, port)
    except OSError as exc:
        raise ValueError(
            f"view: cannot listen on {host}:{port}: {exc.strerror or exc}; pick another port (0: any free one)"
        ) from None
    live = LiveView(core, scene=scene)
    live.server, server.live = server, live
    start(server)
    return live
