"""Recording episodes of a `DrivingCore` to files, one per episode and scene (schema.py).

`record(core, folder)` hooks a `Recorder` onto one core instance: its `reset`,
`reset_scenes`, `step` and `close` are wrapped on that instance, and its simulation's
`read_table` keeps the table the core reads anyway, so a frame costs no extra SUMO reading
of vehicles (only one traffic-light state call per light). A core without a recorder is
untouched and pays nothing.

Per step the recorder keeps the vehicle table's arrays as they are (positions, headings,
sizes, speeds), tags each row with its kind and ego slot (a lookup over the egos' ids and
the social fleet's few held vehicles), and keeps the step's per-ego arrays (one slice per
scene with several); an episode is finished when its scene's episode is over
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
from itertools import repeat
from pathlib import Path
from time import perf_counter, thread_time

import numpy as np

from ..constants import EVENTS
from ..envs.core.events import TRUNCATING
from . import schema
from .mapdata import map_arrays, route_arrays


class _Episode:
    """The frames of one scene's episode, as lists of per-frame arrays."""

    def __init__(self, scene: int, seed, n_agents: int):
        self.scene, self.seed, self.n_agents = scene, seed, n_agents
        self.time: list = []
        self.veh: list[tuple] = []  # per frame: (x, y, heading, length, width, speed, kind, slot, gid)
        self.tl: list = []
        self.ego: list[tuple] = []  # per frame: the EGO_FIELDS


class Recorder:
    """Writes the episodes of `core` into `folder` (see the module docstring); `written`
    lists the files so far. Use `record(core, folder)` to make one."""

    def __init__(self, core, folder: str | os.PathLike):
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"record={str(folder)!r} is a file; give a folder to write the episodes into "
                             "(it is created if missing)")
        folder.mkdir(parents=True, exist_ok=True)
        self.core, self.folder = core, folder
        self.written: list[Path] = []
        self._open: dict[int, _Episode] = {}
        self._table = None
        self._gid: dict[str, int] = {}  # vehicle id -> index into _names (across episodes)
        self._names: list[str] = []
        self._scene_cache: dict[str, int] = {}
        self._static = None  # per scene: map and route fields, made at the first reset
        self._last_ids = None
        self._number = 0
        self.seconds = 0.0  # wall time of the recorder's own work in the env's calls (for benchmarks)
        self.write_seconds = 0.0  # CPU time of the writer thread
        # finished episodes are written by one thread beside the env (compression releases the GIL)
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="marl_drive-recorder")
        self._pending: list = []
        self._wrapped = {name: getattr(core, name) for name in ("reset", "reset_scenes", "step", "close")}
        self._read_table = core.sim.read_table
        core.reset, core.reset_scenes, core.step, core.close = self.reset, self.reset_scenes, self.step, self.close
        core.sim.read_table = self._keep_table
        core.recorder = self

    # -- the wrapped core methods ------------------------------------------------------
    def _keep_table(self):
        self._table = table = self._read_table()
        return table

    def reset(self, seed=None):
        start = perf_counter()
        self._finish(list(self._open), "reset")
        self._table = None
        inner = perf_counter()
        out = self._wrapped["reset"](seed)
        resumed = perf_counter()
        if self._static is None:
            self._static = self._make_static()
        for k in range(self.core.num_envs):
            self._open[k] = _Episode(k, self.core.episode_seed, self.core.n_agents)
        self._frame(out, None)
        self.seconds += perf_counter() - resumed + inner - start
        return out

    def reset_scenes(self, scenes):
        self._table = None
        out = self._wrapped["reset_scenes"](scenes)
        start = perf_counter()
        scenes = np.asarray(scenes)
        scenes = np.flatnonzero(scenes) if scenes.dtype == bool else scenes.astype(np.int64).ravel()
        self._finish([k for k in scenes.tolist() if k in self._open], "reset")
        for k in scenes.tolist():
            self._open[k] = _Episode(k, self.core.episode_seed, self.core.n_agents)
        self._frame(out, None, only=scenes.tolist())
        self.seconds += perf_counter() - start
        return out

    def step(self, actions):
        self._table = None
        out = self._wrapped["step"](actions)
        start = perf_counter()
        self._frame(out, actions)
        over = [k for k in self._open if self.core.scene_over[k]]
        if over:
            self._finish(over, "done")
        self.seconds += perf_counter() - start
        return out

    def close(self):
        try:
            self._finish(list(self._open), "close")
            self.flush()
        finally:
            self._wrapped["close"]()

    # -- frames --------------------------------------------------------------------------
    def _make_static(self) -> list[dict]:
        """Map and route fields of each scene (scene k in its own coordinates: scene 0's)."""
        core = self.core
        net = core.map.net
        if core.num_envs > 1:  # the source network: every scene is a shifted copy of it
            import sumolib

            net = sumolib.net.readNet(str(core.source.net_file), withInternal=True)
        own_ids = [t.getID() for t in net.getTrafficLights()]
        self._tls = [[core.scenes.prefixes[k] + t for t in own_ids] for k in range(core.num_envs)]
        lengths = [len(s) for s in map(core.sim.light_states, ([t] for t in self._tls[0]))]
        starts = np.concatenate(([0], np.cumsum(lengths))).astype(int)
        self._tl_width = int(starts[-1])
        self._all_tls = [t for tls in self._tls for t in tls]
        self._no_action = np.full((core.n, 1), np.nan, np.float32)
        base = map_arrays(net, dict(zip(own_ids, starts[:-1].tolist())))
        N, pitch = core.n_agents, core.scenes.pitch
        routes = [[list(m.route) for m in core.source.missions]] * core.num_envs
        return [{**base, **route_arrays(core.paths, np.arange(k * N, (k + 1) * N), k * pitch if k else 0.0),
                 "_tls": own_ids, "_routes": routes[k]} for k in range(core.num_envs)]

    def _vehicle_columns(self, table):
        """(kind, ego slot, id index) of every table row: worked out again only when the
        vehicle ids change (vehicles came or went), apart from the social fleet's kinds."""
        core = self.core
        if table.ids != self._last_ids:
            n_rows = len(table.ids)
            gid, names = self._gid, self._names
            for vid in table.ids:
                if vid not in gid:
                    gid[vid] = len(names)
                    names.append(vid)
            kind = np.zeros(n_rows, np.int8)
            slot = np.full(n_rows, -1, np.int16)
            rows = np.fromiter(map(table.row.get, core.agent_ids, repeat(-1)), np.int64, core.n)
            there = rows >= 0
            kind[rows[there]] = schema.EGO
            slot[rows[there]] = np.flatnonzero(there) % core.n_agents
            self._columns = (kind, slot, np.fromiter(map(gid.__getitem__, table.ids), np.int32, n_rows))
            if core.num_envs > 1:
                cache = self._scene_cache
                for vid in table.ids:
                    if vid not in cache:
                        head, sep, _ = vid.partition("_")
                        cache[vid] = int(head[1:]) if sep and head[:1] == "s" and head[1:].isdigit() else -1
                scene = np.fromiter(map(cache.__getitem__, table.ids), np.int64, n_rows)
                self._order = np.argsort(scene, kind="stable")
                self._bounds = np.searchsorted(scene[self._order], np.arange(core.num_envs + 1))
            self._last_ids = table.ids
        kind, slot, ids = self._columns
        if core.social is not None:
            held = core.social.vehicles()
            if held:
                kind = kind.copy()
                for vid, state in held.items():
                    r = table.row.get(vid)
                    if r is not None and kind[r] != schema.EGO:
                        kind[r] = schema.SOCIAL if state == "driven" else schema.BUBBLE
        return kind, slot, ids

    def _frame(self, out, actions, only=None) -> None:
        core = self.core
        table = self._table if self._table is not None else self._read_table()
        kind, slot, ids = self._vehicle_columns(table)
        K, N = core.num_envs, core.n_agents
        z = table.z
        cols = (z.real, z.imag, table.heading, table.length, table.width, table.speed, kind, slot, ids)
        if K > 1:
            cols = tuple(c[self._order] for c in cols)
        states = core.sim.light_states(self._all_tls) if self._tl_width else ""
        lights = np.frombuffer(states.encode("ascii"), np.uint8).reshape(K, self._tl_width)
        acts = self._no_action if actions is None else np.array(actions, np.float32).reshape(core.n, -1)
        # the step's arrays are its own; the ego state and missions change in place: copies
        e = core.ego
        ego = (acts, out.reward, out.events, out.active, out.alive, out.terminated, out.truncated,
               e.progress.astype(np.float32), e.speed.astype(np.float32), core.path_of.copy())
        now = core.sim.time()
        for k in (self._open if only is None else only):
            ep = self._open[k]
            ep.time.append(now)
            ep.tl.append(lights[k])
            if K == 1:
                ep.veh.append(cols)
                ep.ego.append(ego)
                continue
            a, b = self._bounds[k], self._bounds[k + 1]
            veh = tuple(c[a:b] for c in cols)
            ep.veh.append((veh[0] - k * core.scenes.pitch,) + veh[1:])
            lo = k * N
            ep.ego.append(tuple(v[lo:lo + N] for v in ego[:-1]) + (ego[-1][lo:lo + N] - lo,))

    # -- files ---------------------------------------------------------------------------
    def _finish(self, scenes, ended: str) -> None:
        self._raise_write_error()
        for k in scenes:
            ep = self._open.pop(k)
            if len(ep.time) > 1:  # a reset with no step after it records nothing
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
            return self._write_episode(ep, ended)
        finally:
            self.write_seconds += thread_time() - start

    def _write_episode(self, ep: _Episode, ended: str) -> Path:
        core, static = self.core, self._static[ep.scene]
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
            **{name: c.astype(np.float32) for name, c in zip(schema.VEHICLE_FIELDS[:6], cols[:6])},
            "veh_kind": cols[6].astype(np.int8), "veh_slot": cols[7].astype(np.int16),
            "veh_id": local_id.astype(np.int32),
            "ego_action": action,
            **{name: a.astype(np.float32) if a.dtype.kind == "f" else
               (a.astype(np.int16) if a.dtype.kind == "i" else a.astype(bool))
               for name, a in zip(schema.EGO_FIELDS[1:], ego)},
            **{k: v for k, v in static.items() if not k.startswith("_")},
        }
        if self.core.scenes.prefixes[ep.scene]:  # vehicle ids in the scene's own names
            p = len(self.core.scenes.prefixes[ep.scene])
            arrays["vehicle_ids"] = np.array([v[p:] if v.startswith(self.core.scenes.prefixes[ep.scene]) else v
                                              for v in arrays["vehicle_ids"].tolist()], dtype=str)
        meta = self._meta(ep, arrays, ended, static)
        arrays["meta"] = np.array(json.dumps(meta))
        path = self._save(arrays)
        self.written.append(path)
        return path

    def _meta(self, ep: _Episode, arrays: dict, ended: str, static: dict) -> dict:
        core = self.core
        events, done = arrays["ego_events"], arrays["ego_terminated"] | arrays["ego_truncated"]
        finishes = []
        for t, i in zip(*np.nonzero(done)):
            counted = core.terminating if arrays["ego_terminated"][t, i] else TRUNCATING
            names = [EVENTS[e] for e in np.flatnonzero(events[t, i] & counted)]
            finishes.append({"slot": int(i), "step": int(t), "outcome": names[0] if names else "done"})
        egos = []
        for i in range(ep.n_agents):
            mine = [f for f in finishes if f["slot"] == i]
            egos.append({"slot": i, "id": f"ego_{i}", "outcome": mine[-1]["outcome"] if mine else schema.UNFINISHED,
                         "finished_step": mine[-1]["step"] if mine else None,
                         "return": round(float(arrays["ego_reward"][:, i].sum()), 4),
                         "route_progress": round(float(arrays["ego_progress"][-1, i]), 2)})
        outcome: dict = {}
        for e in egos:
            outcome[e["outcome"]] = outcome.get(e["outcome"], 0) + 1
        return {"format": schema.FORMAT, "version": schema.VERSION, "scenario": core.source.name,
                "scene": ep.scene, "num_envs": core.num_envs, "n_agents": ep.n_agents, "seed": ep.seed,
                "dt": core.dt, "action": core.config.action, "events": list(EVENTS), "kinds": list(schema.KINDS),
                "frames": len(ep.time), "steps": len(ep.time) - 1, "ended": ended, "egos": egos,
                "finishes": finishes, "outcome": outcome, "tls": static["_tls"], "routes": static["_routes"],
                "created": time.strftime("%Y-%m-%dT%H:%M:%S")}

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
