"""`marl-drive view`: a local, read-only web server for recorded episodes (standard library
`http.server`). It serves its own static files (shipped in the package: no CDN, works
offline) and the recordings it was given, nothing else:

  GET /                      the viewer page (static/index.html)
  GET /static/NAME           viewer.js, viewer.css
  GET /api/episodes          JSON list of the recordings: name, frames, outcomes (or the error)
  GET /api/episode/NAME      one recording as a binary bundle (below); 422 if it is unreadable
  GET /api/live              server-sent events of a running env (`marl_drive.replay.live`)

Any other path, a name that is not one of the listed recordings, `..` or an absolute path
answers 404. A bundle is b"MDRP", a little-endian uint32 header length, a UTF-8 JSON header
({"meta", "vehicle_ids", "fields": {name: {"dtype", "shape", "offset"}}}, padded with
spaces to a multiple of 8 bytes with the 8 before it), then each array's bytes (offsets
from the end of the header, 8-byte aligned), so the page reads them as typed arrays.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np

from . import schema
from .reader import ReplayError, load, summary

STATIC_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
}
_JS_DTYPES = {"float32": "float32", "int32": "int32", "int16": "int16", "int8": "int8", "uint8": "uint8"}


def static_files() -> dict[str, bytes]:
    """The viewer's own files, read from the installed package."""
    folder = resources.files("marl_drive.replay") / "static"
    return {
        item.name: item.read_bytes()
        for item in folder.iterdir()
        if item.is_file() and Path(item.name).suffix in STATIC_TYPES
    }


class Library:
    """The recordings one viewer serves: every `*.npz` in a folder (read afresh on each
    listing, so new episodes appear), or one file."""

    def __init__(self, target):
        target = Path(target)
        if not target.exists():
            raise FileNotFoundError(
                f"{target}: no such recording file or folder (record episodes with "
                "record=DIR, or marl-drive run --record DIR)"
            )
        if target.is_file() and target.suffix != schema.SUFFIX:
            raise ValueError(f"{target}: not a recording ({schema.SUFFIX}); give a recording or a folder of them")
        self.target = target
        self._summaries: dict[str, tuple] = {}

    def names(self) -> list[str]:
        if self.target.is_file():
            return [self.target.name]
        return sorted(
            p.name
            for p in self.target.iterdir()
            if p.suffix == schema.SUFFIX and not p.name.startswith(".") and p.is_file()
        )

    def path(self, name: str) -> Path | None:
        """The file of a listed recording, or None (any other name)."""
        if name not in self.names():
            return None
        return self.target if self.target.is_file() else self.target / name

    def listing(self) -> list[dict]:
        out = []
        for name in self.names():
            path = self.path(name)
            stat = path.stat()
            key = (stat.st_mtime_ns, stat.st_size)
            cached = self._summaries.get(name)
            if cached is None or cached[0] != key:
                try:
                    m = summary(path)
                    entry = {
                        "name": name,
                        "scenario": m["scenario"],
                        "scene": m["scene"],
                        "seed": m["seed"],
                        "steps": m["steps"],
                        "n_agents": m["n_agents"],
                        "outcome": m["outcome"],
                        "egos": [{"slot": e["slot"], "outcome": e["outcome"]} for e in m["egos"]],
                        "ended": m["ended"],
                    }
                except ReplayError as exc:
                    entry = {"name": name, "error": str(exc)}
                cached = self._summaries[name] = (key, entry)
            out.append(cached[1])
        return out


def bundle(path: Path) -> bytes:
    """One recording as the binary bundle the page reads (see the module docstring)."""
    rec = load(path)
    fields, chunks, offset = {}, [], 0
    for name, a in rec.arrays.items():
        if name == "vehicle_ids":
            continue
        a = np.ascontiguousarray(a.astype(np.uint8) if a.dtype == bool else a)
        if a.dtype.name not in _JS_DTYPES:
            a = a.astype(np.float32 if a.dtype.kind == "f" else np.int32)
        fields[name] = {"dtype": _JS_DTYPES[a.dtype.name], "shape": list(a.shape), "offset": offset}
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        chunks.append(raw + b"\0" * (-len(raw) % 8))
        offset += len(chunks[-1])
    header = {"meta": rec.meta, "vehicle_ids": rec.arrays["vehicle_ids"].tolist(), "fields": fields}
    raw = json.dumps(header).encode()
    raw += b" " * (-(8 + len(raw)) % 8)  # the data start 8-byte aligned, right after the header
    return b"MDRP" + np.uint32(len(raw)).astype("<u4").tobytes() + raw + b"".join(chunks)


class ViewerServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, library: Library | None, host: str, port: int, live=None):
        self.library, self.live = library, live
        self.static = static_files()
        super().__init__((host, port), ViewerHandler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"


class ViewerHandler(BaseHTTPRequestHandler):
    server: ViewerServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 - quiet: the command prints its own line
        pass

    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, value) -> None:
        self._send(status, json.dumps(value).encode(), "application/json")

    def _not_found(self) -> None:
        self._json(404, {"error": "not found"})

    def do_HEAD(self):  # noqa: N802 - http.server's naming
        self.do_GET()

    def do_GET(self):  # noqa: N802
        path = urlsplit(self.path).path
        static, library = self.server.static, self.server.library
        if path in ("/", "/index.html"):
            return self._send(200, static["index.html"], STATIC_TYPES[".html"])
        if path.startswith("/static/"):
            name = path[len("/static/") :]
            if name in static and name != "index.html":
                return self._send(200, static[name], STATIC_TYPES[Path(name).suffix])
            return self._not_found()
        if path == "/api/episodes":
            return self._json(
                200, {"episodes": library.listing() if library else [], "live": self.server.live is not None}
            )
        if path.startswith("/api/episode/") and library is not None:
            name = unquote(path[len("/api/episode/") :])
            file = library.path(name) if "/" not in name and "\\" not in name else None
            if file is None:
                return self._not_found()
            try:
                body = bundle(file)
            except ReplayError as exc:
                return self._json(422, {"error": str(exc)})
            return self._send(200, body, "application/octet-stream")
        if path == "/api/live" and self.server.live is not None:
            return self.server.live.stream(self)
        return self._not_found()


def make_server(target=None, host: str = "127.0.0.1", port: int = 8765, live=None) -> ViewerServer:
    """A viewer server of the recordings at `target` (a folder or one file) and/or a live
    source; port 0 picks a free port (see `.url`). Call `serve_forever()` or `start()`."""
    if target is None and live is None:
        raise ValueError("give recordings to view (a folder or a file) or a live source")
    return ViewerServer(Library(target) if target is not None else None, host, port, live)


def start(server: ViewerServer) -> threading.Thread:
    """Serve in a daemon thread (for a live view beside a running env, and for tests)."""
    thread = threading.Thread(target=server.serve_forever, name="marl_drive-viewer", daemon=True)
    thread.start()
    return thread
