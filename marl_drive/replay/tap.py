"""Taps on a `DrivingCore`: the recorder (files) and the live view (a browser) both hook one
core instance the same way and take the same per-step columns.

`CoreTap(core)` wraps that instance's `reset`, `reset_scenes`, `step` and `close`, and its
simulation's `read_table` keeps the table the core reads anyway, so a frame costs no extra
SUMO reading of vehicles (only one traffic-light state call per signalised junction). A
core without a tap is untouched and pays nothing. Several taps stack (each wraps what the
one before left). Subclasses say what happens when scene episodes start (`_started`), at
each frame (`_frame`, which calls `_columns`), when they end (`_ended`) and at close.
"""

from __future__ import annotations

from itertools import repeat
from time import perf_counter

import numpy as np

from . import schema
from .mapdata import map_arrays, route_arrays


class CoreTap:
    def __init__(self, core):
        self.core = core
        self.seconds = 0.0  # wall time of the tap's own work inside the env's calls (for benchmarks)
        self._table = None
        self._gid: dict[str, int] = {}  # vehicle id -> index into _names (across episodes)
        self._names: list[str] = []
        self._scene_cache: dict[str, int] = {}
        self._static = None  # per scene: map and route fields, made at the first reset
        self._last_ids = None
        self._running: set[int] = set()  # scenes whose episode is under way
        self._wrapped = {name: getattr(core, name) for name in ("reset", "reset_scenes", "step", "close")}
        self._read_table = core.sim.read_table
        core.reset, core.reset_scenes, core.step, core.close = self.reset, self.reset_scenes, self.step, self.close
        core.sim.read_table = self._keep_table

    # -- what a subclass does ------------------------------------------------------------
    def _started(self, scenes: list[int]) -> None:
        """The episodes of `scenes` start (their first frame follows)."""

    def _frame(self, out, actions, scenes) -> None:
        """One frame of the running `scenes` (`out`: the core's CoreStep, `actions`: None after a reset)."""

    def _ended(self, scenes: list[int], how: str) -> None:
        """The episodes of `scenes` ended: "done", or cut short by a "reset" or "close"."""

    def _closing(self) -> None:
        """The env closes (after `_ended(..., "close")`, before SUMO closes)."""

    # -- the wrapped core methods ----------------------------------------------------------
    def _keep_table(self):
        self._table = table = self._read_table()
        return table

    def reset(self, seed=None):
        start = perf_counter()
        self._end(list(self._running), "reset")
        self._table = None
        inner = perf_counter()
        out = self._wrapped["reset"](seed)
        resumed = perf_counter()
        if self._static is None:
            self._static = self._make_static()
        scenes = list(range(self.core.num_envs))
        self._running.update(scenes)
        self._started(scenes)
        self._frame(out, None, scenes)
        self.seconds += perf_counter() - resumed + inner - start
        return out

    def reset_scenes(self, scenes):
        self._table = None
        out = self._wrapped["reset_scenes"](scenes)
        start = perf_counter()
        scenes = np.asarray(scenes)
        scenes = (np.flatnonzero(scenes) if scenes.dtype == bool else scenes.astype(np.int64).ravel()).tolist()
        self._end([k for k in scenes if k in self._running], "reset")
        self._running.update(scenes)
        self._started(scenes)
        self._frame(out, None, scenes)
        self.seconds += perf_counter() - start
        return out

    def step(self, actions):
        self._table = None
        out = self._wrapped["step"](actions)
        start = perf_counter()
        self._frame(out, actions, self._running)
        over = [k for k in self._running if self.core.scene_over[k]]
        if over:
            self._end(over, "done")
        self.seconds += perf_counter() - start
        return out

    def close(self):
        try:
            self._end(list(self._running), "close")
            self._closing()
        finally:
            self._wrapped["close"]()

    def _end(self, scenes: list[int], how: str) -> None:
        if scenes:
            self._running.difference_update(scenes)
            self._ended(scenes, how)

    # -- columns -------------------------------------------------------------------------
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
        base = map_arrays(net, dict(zip(own_ids, starts[:-1].tolist(), strict=False)))
        N, pitch = core.n_agents, core.scenes.pitch
        routes = [[list(m.route) for m in core.source.missions]] * core.num_envs
        return [
            {
                **base,
                **route_arrays(core.paths, np.arange(k * N, (k + 1) * N), k * pitch if k else 0.0),
                "_tls": own_ids,
                "_routes": routes[k],
            }
            for k in range(core.num_envs)
        ]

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
            self._cached = (kind, slot, np.fromiter(map(gid.__getitem__, table.ids), np.int32, n_rows))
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
        kind, slot, ids = self._cached
        if core.social is not None:
            held = core.social.vehicles()
            if held:
                kind = kind.copy()
                for vid, state in held.items():
                    r = table.row.get(vid)
                    if r is not None and kind[r] != schema.EGO:
                        kind[r] = schema.SOCIAL if state == "driven" else schema.BUBBLE
        return kind, slot, ids

    def _columns(self, out, actions):
        """This frame's arrays: (time, vehicle columns (9, scene-sorted with several scenes),
        light states (num_envs, width), per-ego arrays (10, all slots))."""
        core = self.core
        table = self._table if self._table is not None else self._read_table()
        kind, slot, ids = self._vehicle_columns(table)
        z = table.z
        cols = (z.real, z.imag, table.heading, table.length, table.width, table.speed, kind, slot, ids)
        if core.num_envs > 1:
            cols = tuple(c[self._order] for c in cols)
        states = core.sim.light_states(self._all_tls) if self._tl_width else ""
        lights = np.frombuffer(states.encode("ascii"), np.uint8).reshape(core.num_envs, self._tl_width)
        acts = self._no_action if actions is None else np.array(actions, np.float32).reshape(core.n, -1)
        # the step's arrays are its own; the ego state and missions change in place: copies
        e = core.ego
        ego = (
            acts,
            out.reward,
            out.events,
            out.active,
            out.alive,
            out.terminated,
            out.truncated,
            e.progress.astype(np.float32),
            e.speed.astype(np.float32),
            core.path_of.copy(),
        )
        return core.sim.time(), cols, lights, ego

    def _scene_part(self, k: int, cols, ego):
        """Scene k's vehicle columns (in its own coordinates) and per-ego arrays."""
        core = self.core
        if core.num_envs == 1:
            return cols, ego
        a, b = self._bounds[k], self._bounds[k + 1]
        veh = tuple(c[a:b] for c in cols)
        lo, N = k * core.n_agents, core.n_agents
        return (
            (veh[0] - k * core.scenes.pitch,) + veh[1:],
            tuple(v[lo : lo + N] for v in ego[:-1]) + (ego[-1][lo : lo + N] - lo,),
        )
