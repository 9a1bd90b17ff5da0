"""Recording episodes of a `DrivingCore` to files, one per episode and scene (schema.py).

`record(core, folder)` puts a `Recorder` on one core instance (a `tap.CoreTap`: its
episode methods are wrapped on that instance, and it takes the arrays the core has read
anyway). A core without a recorder is untouched and pays nothing.

Per step the recorder keeps the vehicle table's arrays as they are (positions, headings,
sizes, speeds), tagged with kinds and ego slots, and the step's per-ego arrays (one slice
per scene with several); an episode is finished when its scene's episode is over
(`core.scene_over`), or at the next reset or close (then unfinished egos say so), and one
writer thread beside the env stacks it and writes its file, so the step does not wait for
compression. `close()` (or `flush()`) waits for the writes; `written` lists the files.
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from time import thread_time

import numpy as np

from ..constants import EVENTS
from ..envs.core.events import TRUNCATING
from . import schema
from .tap import CoreTap


class _Episode:
    """The frames of one scene's episode, as lists of per-frame arrays."""

    def __init__(self, scene: int, seed, n_agents: int):
        self.scene, self.seed, self.n_agents = scene, seed, n_agents
        self.time: list = []
        self.veh: list[tuple] = []  # per frame: (x, y, heading, length, width, speed, kind, slot, gid)
        self.tl: list = []
        self.ego: list[tuple] = []  # per frame: the EGO_FIELDS


class EpisodeTap(CoreTap):
    """A tap that collects each scene episode's frames and assembles them into the arrays of
    the recording format when the episode ends (`_assemble`); subclasses keep them."""

    def __init__(self, core):
        self._open: dict[int, _Episode] = {}
        super().__init__(core)

    def _started(self, scenes) -> None:
        for k in scenes:
            self._open[k] = _Episode(k, self.core.episode_seed, self.core.n_agents)

    def _frame(self, out, actions, scenes) -> None:
        if not self._open:
            return
        now, cols, lights, ego = self._columns(out, actions)
        for k in scenes:
            ep = self._open.get(k)
            if ep is None:
                continue
            veh, mine = self._scene_part(k, cols, ego)
            ep.time.append(now)
            ep.tl.append(lights[k])
            ep.veh.append(veh)
            ep.ego.append(mine)

    # -- the recording format ----------------------------------------------------------------
    def _assemble(self, ep: _Episode, ended: str) -> dict:
        static = self._static[ep.scene]
        T, N = len(ep.time), ep.n_agents
        counts = np.array([len(v[0]) for v in ep.veh])
        cols = [np.concatenate([v[i] for v in ep.veh]) for i in range(9)]
        used, local_id = np.unique(cols[8], return_inverse=True)
        width = max(e[0].shape[-1] for e in ep.ego[1:])
        action = np.full((T, N, width), np.nan, np.float32)
        for t, e in enumerate(ep.ego[1:], 1):
            action[t] = e[0]
        ego = [np.stack([e[i] for e in ep.ego]) for i in range(1, len(schema.EGO_FIELDS))]
        arrays = {
            "veh_offsets": np.concatenate(([0], np.cumsum(counts))).astype(np.int32),
            "time": np.asarray(ep.time, np.float32),
            "tl_state": np.stack(ep.tl) if ep.tl else np.zeros((T, 0), np.uint8),
            "vehicle_ids": np.array([self._names[g] for g in used.tolist()], dtype=str),
            **{name: c.astype(np.float32) for name, c in zip(schema.VEHICLE_FIELDS[:6], cols[:6], strict=False)},
            "veh_kind": cols[6].astype(np.int8),
            "veh_slot": cols[7].astype(np.int16),
            "veh_id": local_id.astype(np.int32),
            "ego_action": action,
            **{
                name: a.astype(np.float32)
                if a.dtype.kind == "f"
                else (a.astype(np.int16) if a.dtype.kind == "i" else a.astype(bool))
                for name, a in zip(schema.EGO_FIELDS[1:], ego, strict=False)
            },
            **{k: v for k, v in static.items() if not k.startswith("_")},
        }
        if self.core.scenes.prefixes[ep.scene]:  # vehicle ids in the scene's own names
            p = len(self.core.scenes.prefixes[ep.scene])
            arrays["vehicle_ids"] = np.array(
                [
                    v[p:] if v.startswith(self.core.scenes.prefixes[ep.scene]) else v
                    for v in arrays["vehicle_ids"].tolist()
                ],
                dtype=str,
            )
        arrays["meta"] = np.array(json.dumps(self._meta(ep, arrays, ended, static)))
        return arrays

    def _meta(self, ep: _Episode, arrays: dict, ended: str, static: dict) -> dict:
        core = self.core
        events, done = arrays["ego_events"], arrays["ego_terminated"] | arrays["ego_truncated"]
        finishes = []
        for t, i in zip(*np.nonzero(done), strict=False):
            counted = core.terminating if arrays["ego_terminated"][t, i] else TRUNCATING
            names = [EVENTS[e] for e in np.flatnonzero(events[t, i] & counted)]
            finishes.append({"slot": int(i), "step": int(t), "outcome": names[0] if names else "done"})
        egos = []
        for i in range(ep.n_agents):
            mine = [f for f in finishes if f["slot"] == i]
            egos.append(
                {
                    "slot": i,
                    "id": f"ego_{i}",
                    "outcome": mine[-1]["outcome"] if mine else schema.UNFINISHED,
                    "finished_step": mine[-1]["step"] if mine else None,
                    "return": round(float(arrays["ego_reward"][:, i].sum()), 4),
                    "route_progress": round(float(arrays["ego_progress"][-1, i]), 2),
                }
            )
        outcome: dict = {}
        for e in egos:
            outcome[e["outcome"]] = outcome.get(e["outcome"], 0) + 1
        return {
            "format": schema.FORMAT,
            "version": schema.VERSION,
            "scenario": core.source.name,
            "scene": ep.scene,
            "num_envs": core.num_envs,
            "n_agents": ep.n_agents,
            "seed": ep.seed,
            "dt": core.dt,
            "action": core.config.action,
            "events": list(EVENTS),
            "kinds": list(schema.KINDS),
            "frames": len(ep.time),
            "steps": len(ep.time) - 1,
            "ended": ended,
            "egos": egos,
            "finishes": finishes,
            "outcome": outcome,
            "tls": static["_tls"],
            "routes": static["_routes"],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }


class Capture(EpisodeTap):
    """Keeps the first `limit` episodes of scene 0 in memory as `Recording`s (`recordings`):
    what an evaluation video is drawn from. Later episodes cost only the tap's wrapper."""

    def __init__(self, core, limit: int = 1):
        self.limit, self.recordings = limit, []
        super().__init__(core)

    def _started(self, scenes) -> None:
        if 0 in scenes and len(self.recordings) + len(self._open) < self.limit:
            super()._started([0])

    def _ended(self, scenes, how: str) -> None:
        from .reader import Recording

        for k in scenes:
            ep = self._open.pop(k, None)
            if ep is not None and len(ep.time) > 1:
                arrays = self._assemble(ep, how)
                meta = json.loads(str(arrays.pop("meta")))
                self.recordings.append(Recording(Path(f"<episode {len(self.recordings)}>"), meta, arrays))


class Recorder(EpisodeTap):
    """Writes the episodes of `core` into `folder` (see the module docstring); `written`
    lists the files so far. Use `record(core, folder)` to make one."""

    def __init__(self, core, folder: str | os.PathLike):
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise ValueError(
                f"record={str(folder)!r} is a file; give a folder to write the episodes into (it is created if missing)"
            )
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.written: list[Path] = []
        self._number = 0
        self.write_seconds = 0.0  # CPU time of the writer thread
        self._writer = None  # one thread beside the env writes the files (compression releases the GIL)
        self._pending: list = []
        super().__init__(core)
        core.recorder = self

    def _ended(self, scenes, how: str) -> None:
        self._finish(scenes, how)

    def _closing(self) -> None:
        self.flush()
        if self._writer is not None:
            self._writer.shutdown()
            self._writer = None

    # -- files ---------------------------------------------------------------------------
    def _finish(self, scenes, ended: str) -> None:
        self._raise_write_error()
        for k in scenes:
            ep = self._open.pop(k)
            if len(ep.time) > 1:  # a reset with no step after it records nothing
                if self._writer is None:
                    self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="marl_drive-recorder")
                self._pending.append(self._writer.submit(self._write, ep, ended))

    def flush(self) -> list[Path]:
        """Wait until every finished episode is on disk; returns `written`."""
        while self._pending:
            self._pending.pop(0).result()
        return self.written

    def _raise_write_error(self) -> None:
        done = [f for f in self._pending if f.done()]
        for f in done:
            self._pending.remove(f)
            f.result()  # raises what writing raised

    def _write(self, ep: _Episode, ended: str) -> Path:
        start = thread_time()
        try:
            path = self._save(self._assemble(ep, ended))
            self.written.append(path)
            return path
        except OSError as exc:
            raise OSError(f"recording: writing an episode into {self.folder} failed: {exc}") from exc
        finally:
            self.write_seconds += thread_time() - start

    def _save(self, arrays: dict) -> Path:
        """Write an .npz (deflate level 1: most of the size gain for a fraction of the time)
        under a temporary name, then link it to the next free episode_NNNNN.npz: several
        processes may record into one folder, and no reader ever sees a partial file."""
        tmp = self.folder / f".episode-{os.getpid()}-{id(self)}-{self._number}.tmp"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
            for name, a in arrays.items():
                with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
        try:
            while True:
                path = self.folder / f"episode_{self._number:05d}{schema.SUFFIX}"
                self._number += 1
                try:
                    os.link(tmp, path)
                    return path
                except FileExistsError:
                    continue
        finally:
            tmp.unlink()


def record(core, folder) -> Recorder:
    """Record every episode of `core` into `folder` (created if missing); returns the
    recorder (also at `core.recorder`)."""
    if getattr(core, "recorder", None) is not None:
        raise ValueError(f"this environment already records into {str(core.recorder.folder)!r}")
    return Recorder(core, folder)
