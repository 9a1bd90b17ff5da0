"""Social vehicles: SUMO vehicles that zoo agents drive, beside the egos.

Two sources fill the fleet's slots: bubbles (zones where background vehicles are taken
over: observed in the airlock, driven inside, handed back to SUMO on leaving) and social
agents placed by the scenario (driven from the start). The fleet is a second batch of
"controlled rows", laid out like the egos' (an `EgoState` over its slots, a route library
indexed by `path_of`), so the same kernels update its state and build its observations,
and each zoo agent gets one `act` call per step for all of its vehicles.

Per step the Python work is a few calls per bubble and per zoo agent, plus one step per
vehicle that enters or leaves a bubble; the per-vehicle work runs in the kernels or as
libsumo calls mapped over id lists (readings, commands), as for the egos.
"""
from __future__ import annotations

from itertools import repeat
from typing import TYPE_CHECKING

import numpy as np

from ...scenarios.spec import EGO_TYPE
from . import kernels
from . import observations as obs_lib
from .actions import check_box_actions, check_lane_actions, make_controller
from .events import COLLISION, EVENTS, LOST, OFF_ROAD, REACHED_GOAL
from .observations import EgoState
from .roadmap import RouteLibrary
from .sim import TraCIException, VehicleTable

if TYPE_CHECKING:
    from .core import DrivingCore

FREE, OBSERVED, DRIVEN = 0, 1, 2  # slot states: empty, in an airlock (SUMO drives), driven by a zoo agent
SOCIAL_PREFIX = "social_"  # ids of the vehicles placed for social agents
_PROJECTION_WINDOW = 20
MAX_CAPTURED_ROUTES = 256  # distinct routes of captured vehicles kept across episodes
OUTCOMES = ("collision", "off_road", "reached_goal", "lost")
_OUTCOME_EVENTS = [EVENTS.index(name) for name in OUTCOMES]


def _take(obs: dict, idx: np.ndarray) -> dict:
    return {k: _take(v, idx) if isinstance(v, dict) else v[idx] for k, v in obs.items()}


class SocialFleet:
    """The social vehicles of one `DrivingCore` (see the module docstring)."""

    def __init__(self, core: "DrivingCore"):
        from ... import zoo
        from ..config import OBSERVATION_KINDS

        c = self.config = core.config
        self.core, self.sim = core, core.sim
        self.dynamic = core.dynamic
        self.bubbles = c.bubbles
        # slot blocks: each bubble's capacity, then each social agent group's count
        sizes = [b.capacity for b in c.bubbles] + [g.count for g in c.social_agents]
        starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        self.n = n = int(starts[-1])
        self.block = [(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]
        nb = len(c.bubbles)
        self.owner = np.full(n, -1, np.int64)  # bubble of each slot; -1: placed vehicles
        for b in range(nb):
            self.owner[slice(*self.block[b])] = b
        # one zoo agent per distinct name, for all its bubbles and groups
        names = list(dict.fromkeys([b.agent for b in c.bubbles] + [g.agent for g in c.social_agents]))
        full_space = obs_lib.spaces(OBSERVATION_KINDS, c.neighbors, c.waypoints, c.occupancy_size, c.rgb_size)
        self.agents = []
        for name in names:
            try:
                self.agents.append(zoo.make(name, env=core, observations=OBSERVATION_KINDS,
                                            observation_space=full_space))
            except ValueError as exc:
                raise ValueError(f"social zoo agent {name!r}: {exc}") from None
        agent_of_block = [names.index(b.agent) for b in c.bubbles] + [names.index(g.agent) for g in c.social_agents]
        self.agent_of = np.zeros(n, np.int64)
        for (a, b), k in zip(self.block, agent_of_block):
            self.agent_of[a:b] = k
        self.agent_slots = [np.flatnonzero(self.agent_of == k) for k in range(len(names))]
        self.sumo_driven = np.array([bool(a.sumo_driven) for a in self.agents])[self.agent_of] \
            if n else np.zeros(0, bool)
        kinds = {k for a in self.agents for k in a.observations} or {"ego"}
        self.kinds = [k for k in OBSERVATION_KINDS if k in kinds]
        if self.kinds_need_raster() and core.raster is None:
            core.raster = core._make_raster()
        # zones: circles (centre, radius), polygons (radius 0, vertices), following circles
        self.centre = np.array([complex(*b.zone.centre) for b in c.bubbles], complex)
        self.radius = np.array([b.zone.radius for b in c.bubbles], float)
        self.margin = np.array([b.airlock for b in c.bubbles], float)
        verts = [complex(*v) for b in c.bubbles for v in b.zone.vertices]
        self.vertices = np.array(verts or [0j], complex)
        self.first_vertex = np.concatenate(([0], np.cumsum([len(b.zone.vertices) for b in c.bubbles]))).astype(np.int64)
        self.follow = np.array([core.agent_ids.index(b.zone.follow) if b.zone.follow else -1 for b in c.bubbles],
                               np.int64)
        self.vtypes = [None if b.vtypes is None else set(b.vtypes) for b in c.bubbles]
        self._allowed = np.zeros((nb, 0), bool)  # (n_bubbles, n_vtype_codes), grown as types appear
        # state of the slots, laid out like the egos'
        self.library = RouteLibrary(core.map, c.waypoint_spacing)
        self.placed = [(f"{SOCIAL_PREFIX}{i}", m) for i, m in enumerate(core.built.social_missions)]
        self.placed_rows = self.library.rows([m.route for _, m in self.placed])
        self.n_placed_routes = len(self.library)  # rows of the placed routes come first
        self.placed_slots = np.concatenate([np.arange(*blk) for blk in self.block[nb:]] or [np.zeros(0, np.int64)])
        self.ids: list = [None] * n
        self.state = np.zeros(n, np.int8)
        self.ego = EgoState.zeros(n)
        self.path_of = np.zeros(n, np.int64)
        self.goal_progress = np.zeros(n)
        self.has_goal = np.zeros(n, bool)
        self.anchor_z = np.zeros(n, complex)
        self.anchor_t = np.zeros(n)
        self.saved_modes = np.zeros((n, 2), np.int64)
        self.saved_route: list = [None] * n
        self.fresh = np.zeros(n, bool)  # slots read for the first time at the next update
        self._sync = np.zeros(n, bool)  # dynamic: slots whose bicycle state takes SUMO's at the next read
        self.cooldown: dict[str, int] = {}  # handed back, not taken again until out of the airlock
        self._routes: dict[str, tuple[str, ...]] = {}  # SUMO route id -> edges (routes do not change)
        self.controller = make_controller(self.sim, self.ids, c, core.built, core.dt)
        self.pending = np.zeros((n, 3)) if self.dynamic else np.zeros(n, np.int64)
        self.controller.ids = self.ids  # the controller follows the slots' vehicles
        self.own_modes = (0, 0) if self.dynamic else c.sumo_modes
        self.last_events: dict[str, list[str]] = {}
        self.stats = self._zero_stats()

    def kinds_need_raster(self) -> bool:
        return self.dynamic or bool({"occupancy_grid", "drivable_area", "top_down_rgb"} & set(self.kinds))

    def _zero_stats(self) -> dict:
        return {"captured": 0, "released": 0, "driven_steps": 0, "max_driven": 0,
                **{k: 0 for k in OUTCOMES}}

    # -- episode ---------------------------------------------------------------------
    def add_placed(self, seed: int) -> list[str]:
        """Add the placed social vehicles to SUMO (at reset, with the egos); returns their ids."""
        from .core import SUMO_DRIVER_MODES

        self.ids[:] = [None] * self.n
        self.state[:] = FREE
        self.fresh[:] = False
        self.cooldown.clear()
        self.last_events = {}
        self.stats = self._zero_stats()
        if len(self.library) > self.n_placed_routes + MAX_CAPTURED_ROUTES:
            self.library.forget_after(self.n_placed_routes)  # no captured vehicle uses a row now
            self._routes.clear()
        for k, agent in enumerate(self.agents):
            agent.reset(None if seed is None else (int(seed) + 7919 * (k + 1)) % (2**31 - 1))
        for s, (vid, m) in zip(self.placed_slots.tolist(), self.placed):
            modes = SUMO_DRIVER_MODES if self.sumo_driven[s] else self.own_modes
            try:
                self.sim.add_vehicle(vid, m.route, type_id=EGO_TYPE, lane=m.start_lane, pos=m.start_pos,
                                     speed=m.start_speed, speed_mode=modes[0], lane_change_mode=modes[1])
            except TraCIException as exc:
                from .sim import SimulationError
                raise SimulationError(f"could not add social vehicle {vid} with mission {m}: {exc}") from exc
        return [vid for vid, _ in self.placed]

    def start(self, table: VehicleTable) -> None:
        """After the reset's insertion: the placed vehicles take their slots."""
        paths = self.library
        for (vid, m), s, row in zip(self.placed, self.placed_slots.tolist(), self.placed_rows):
            self.ids[s] = vid
            self.state[s] = DRIVEN
            self.path_of[s] = row
            self.has_goal[s] = m.goal_pos is not None
            off = paths.offsets[row]
            n_edges = len(m.route)
            self.goal_progress[s] = off[n_edges - 1] + m.goal_pos if m.goal_pos is not None else paths.length[row]
            self._fresh_slot(s, table)
        self.update(table, None)

    def _fresh_slot(self, s: int, table: VehicleTable) -> None:
        self.fresh[s] = True
        self.anchor_z[s] = np.inf
        self.anchor_t[s] = self.sim.time()
        if self.dynamic:
            self.controller.half_length[s] = 0.5 * table.length[table.row[self.ids[s]]]
        else:
            self.controller.commanded[s] = np.nan

    # -- acting ----------------------------------------------------------------------
    def apply(self) -> None:
        """Send the pending actions of the driven vehicles (once per SUMO step when dynamic)."""
        driven = (self.state == DRIVEN) & ~self.sumo_driven
        if not driven.any():
            return
        if self.dynamic:  # a refused command leaves the vehicle where it is; SUMO reports the rest
            self.controller.apply(self.pending, driven)
        else:
            self.controller.apply(self.pending, driven, self.ego.speed, self.ego.speed_limit)

    # -- after each step -------------------------------------------------------------
    def update(self, table: VehicleTable, report) -> None:
        """Outcomes, bubble entries and exits, state, observations and the next actions."""
        n = self.n
        ev = np.zeros((n, len(EVENTS)), bool)
        self._gone: dict[str, list[str]] = {}  # events of vehicles whose slots this update frees
        rows = self._rows(table)
        tracked = self.state != FREE
        if report is not None:
            self._sumo_outcomes(report, rows, tracked, ev)
        if len(self.bubbles):
            self._bubbles(table, rows)
        live = np.flatnonzero((self.state != FREE) & (rows >= 0))
        self._read(table, rows, live, ev)
        self._outcomes(table, live, ev)
        driven = self.state == DRIVEN
        count = int(driven.sum())
        self.stats["driven_steps"] += count
        self.stats["max_driven"] = max(self.stats["max_driven"], count)
        self._decide(table, ev)

    def _rows(self, table: VehicleTable) -> np.ndarray:
        rows = np.full(self.n, -1, np.int64)
        slots = np.flatnonzero(self.state != FREE)
        if slots.size:
            ids = [self.ids[s] for s in slots.tolist()]
            rows[slots] = np.fromiter(map(table.row.get, ids, repeat(-1)), np.int64, slots.size)
        return rows

    def _flags(self, slots: np.ndarray, ids: set) -> np.ndarray:
        """(len(slots),) bool: which slots' vehicles are in `ids` (a few ids, usually none)."""
        out = np.zeros(slots.size, bool)
        if ids and slots.size:
            where = {self.ids[s]: i for i, s in enumerate(slots.tolist())} if len(ids) < slots.size else None
            if where is None:
                return np.fromiter((self.ids[s] in ids for s in slots.tolist()), bool, slots.size)
            for vid in ids:
                i = where.get(vid)
                if i is not None:
                    out[i] = True
        return out

    def _sumo_outcomes(self, report, rows, tracked, ev) -> None:
        """Arrivals, SUMO-reported collisions (lane actions), teleports and vanished vehicles."""
        slots = np.flatnonzero(tracked)
        if not slots.size:
            return
        arrived = self._flags(slots, report.arrived)
        teleported = self._flags(slots, report.teleported)
        gone = (rows[slots] < 0) & ~arrived
        ev[slots[arrived], REACHED_GOAL] = True
        ev[slots[gone | teleported], LOST] = True
        if not self.dynamic:
            ev[slots[self._flags(slots, report.collided)], COLLISION] = True
        driven = self.state[slots] == DRIVEN
        self.stats["reached_goal"] += int((arrived & driven).sum())
        self.stats["lost"] += int(((gone | teleported) & driven).sum())
        for s, jumped in zip(slots[arrived | gone | teleported].tolist(), teleported[arrived | gone | teleported]):
            self._gone[self.ids[s]] = [EVENTS[i] for i in np.flatnonzero(ev[s])]
            if jumped and self.state[s] == DRIVEN and rows[s] >= 0:
                self._hand_back(s, force=True)  # SUMO teleports it: its own again
            self._free(s)
            rows[s] = -1

    def _free(self, s: int) -> None:
        self.state[s] = FREE
        self.ids[s] = None
        self.saved_route[s] = None

    def _bubbles(self, table: VehicleTable, rows: np.ndarray) -> None:
        core = self.core
        m = len(table.ids)
        centre, radius = self.centre.copy(), self.radius.copy()
        follows = np.flatnonzero(self.follow >= 0)
        if follows.size:  # circles moving with an ego: off while the ego is not in SUMO
            e = self.follow[follows]
            here = core.alive[e] & (core.ego.row[e] >= 0)
            centre[follows] = core.ego.z[e] + self.centre[follows] * core.ego.u[e]
            radius[follows] = np.where(here, self.radius[follows], -1.0)
        inner = np.zeros((len(self.bubbles), m), bool)
        outer = np.zeros((len(self.bubbles), m), bool)
        kernels.zones(table.z, centre, radius, self.margin, self.vertices, self.first_vertex, inner, outer)
        # vehicles held: drive the ones that entered, hand back the ones that left
        held = np.flatnonzero((self.state != FREE) & (self.owner >= 0) & (rows >= 0))
        if held.size:
            b, r = self.owner[held], rows[held]
            ins, outs = inner[b, r], outer[b, r]
            st = self.state[held]
            for s in held[(st == OBSERVED) & ins].tolist():
                self._take_over(s)
            for s in held[(st == DRIVEN) & ~ins].tolist():
                if self._hand_back(s):
                    self.cooldown[self.ids[s]] = int(self.owner[s])
                    self._free(s)
            for s in held[(st == OBSERVED) & ~outs].tolist():
                self._free(s)
        # vehicles that may be taken: in an airlock, not an ego, not held, not cooling down
        free_row = np.ones(m, bool)
        ego_rows = core.ego.row[core.alive & (core.ego.row >= 0)]
        free_row[ego_rows] = False
        now_rows = rows[(self.state != FREE) & (rows >= 0)]
        free_row[now_rows] = False
        for vid, b in list(self.cooldown.items()):
            r = table.row.get(vid)
            if r is None or not outer[b, r]:
                del self.cooldown[vid]
            else:
                free_row[r] = False
        vtype = table.vtype
        if self._allowed.shape[1] < len(self.sim.vtype_code):
            self._grow_allowed()
        entering = outer & ~inner & free_row & self._allowed[:, vtype]
        for b in np.flatnonzero(entering.any(axis=1)).tolist():
            lo, hi = self.block[b]
            room = np.flatnonzero(self.state[lo:hi] == FREE) + lo
            cand = np.flatnonzero(entering[b] & free_row)[: room.size]
            if cand.size:
                self._capture(room[: cand.size], cand, table)
                rows[room[: cand.size]] = cand
                free_row[cand] = False

    def _grow_allowed(self) -> None:
        codes = self.sim.vtype_code
        allowed = np.zeros((len(self.bubbles), len(codes)), bool)
        for name, code in codes.items():
            for b, types in enumerate(self.vtypes):
                allowed[b, code] = name != EGO_TYPE and (types is None or name in types)
        self._allowed = allowed

    def _capture(self, slots: np.ndarray, table_rows: np.ndarray, table: VehicleTable) -> None:
        """Start observing the vehicles at `table_rows` in `slots` (SUMO still drives them)."""
        ids = [table.ids[r] for r in table_rows.tolist()]
        routes = [self._route_of(v) for v in ids]
        path_rows = self.library.rows(routes)
        for s, vid, route, prow in zip(slots.tolist(), ids, routes, path_rows):
            self.ids[s] = vid
            self.state[s] = OBSERVED
            self.path_of[s] = prow
            self.has_goal[s] = False  # a background vehicle's destination is its route's end
            self.goal_progress[s] = self.library.length[prow]
            self.saved_route[s] = route
            self.saved_modes[s] = self.sim.modes(vid)
            self._fresh_slot(s, table)
        self.stats["captured"] += len(ids)

    def _route_of(self, vid: str) -> tuple[str, ...]:
        """A vehicle's route edges; vehicles of one named route share one reading."""
        route_id = self.sim.route_id(vid)
        route = self._routes.get(route_id)
        if route is None:
            route = self.sim.route(vid)[0]
            if not route_id.startswith("!"):  # SUMO's ids for replaced routes are per vehicle
                self._routes[route_id] = route
        return route

    def _take_over(self, s: int) -> None:
        self.state[s] = DRIVEN
        if self.sumo_driven[s]:
            return  # an agent that leaves its vehicles to SUMO
        self.sim.set_modes(self.ids[s], *self.own_modes)
        if self.dynamic:
            self._sync[s] = True
        else:
            self.controller.commanded[s] = np.nan

    def _hand_back(self, s: int, force: bool = False) -> bool:
        """SUMO drives the vehicle again, on its route; False: not possible yet (retry)."""
        vid = self.ids[s]
        if not self.sumo_driven[s]:
            if self.dynamic and not self._route_restored(s, vid) and not force:
                return False  # on a junction or off its route: keep driving it a little longer
            try:
                self.sim.set_modes(vid, *(int(x) for x in self.saved_modes[s]))
            except TraCIException:
                pass
        self.stats["released"] += 1
        return True

    def _route_restored(self, s: int, vid: str) -> bool:
        """moveToXY may remap a vehicle's route: put the rest of the route it had back."""
        route, index = self.sim.route(vid)
        saved = self.saved_route[s]
        rest = route[index:]
        if len(rest) <= len(saved) and rest == saved[len(saved) - len(rest):]:
            return True  # still the tail of the route it came with
        road = self.sim.road(vid)
        # where our progress puts it on the saved route (the route may pass an edge more than once)
        edge = int(np.searchsorted(self.library.offsets[self.path_of[s]], self.ego.progress[s], "right")) - 1
        at = [i for i in range(max(edge - 1, 0), len(saved)) if saved[i] == road]
        if not at:
            return False
        try:
            self.sim.set_route(vid, saved[at[0]:])
        except TraCIException:
            return False
        return True

    def _read(self, table: VehicleTable, rows: np.ndarray, live: np.ndarray, ev: np.ndarray) -> None:
        e, m, p = self.ego, self.core.map, self.library
        e.row[:] = -1
        e.row[live] = rows[live]
        if not live.size:
            return
        ids = [self.ids[s] for s in live.tolist()]
        r = self.sim.read_egos(ids, m.lane_row)
        init = self.fresh.copy()
        given = np.zeros(self.n, bool)
        if self.dynamic:  # vehicles we move: progress from their position (SUMO may remap routes)
            given = (self.state == DRIVEN) & ~self.sumo_driven & ~init
            moved = live[given[live]]
            if moved.size:
                rr = rows[moved]
                front = table.z[rr] + 0.5 * table.length[rr] * table.u[rr]
                z = np.zeros(self.n, complex)
                z[moved] = front
                kernels.project_progress(p.points, p.n_points, p.spacing, z, moved, self.path_of, e.progress,
                                         _PROJECTION_WINDOW)
        kernels.update_egos(
            live, self.path_of, rows, table.z, table.u, table.heading, table.speed, table.length,
            r.lane_row, r.lane_index, r.lane_pos, r.lateral, r.route_index, r.accel,
            m.lane_speed, m.lane_internal, m.lane_edge, m.lane_junction_offset, m.lane_chain_length,
            p.on_route, p.offsets, p.edge_len, p.track_of,
            self.goal_progress, self.has_goal, p.points, p.n_points, p.spacing, self.core.dt, init,
            self.sim.time(), given, self.config.not_moving_distance, self.config.not_moving_seconds,
            e.z, e.u, e.heading, e.speed, e.accel, e.yaw_rate, e.lane_index, e.tracks, e.lateral,
            e.speed_limit, e.progress, e.distance_to_goal, self.anchor_z, self.anchor_t, ev)
        self.fresh[live] = False
        if self.dynamic:
            by_sumo = np.zeros(self.n, bool)  # SUMO drives these: the bicycle state follows it
            by_sumo[live] = (self.state[live] == OBSERVED) | self.sumo_driven[live] | init[live] | self._sync[live]
            self.controller.sync(by_sumo, e.z, e.heading, e.speed)
            self._sync[:] = False
            e.steering[live] = self.controller.steer[live]

    def _outcomes(self, table: VehicleTable, live: np.ndarray, ev: np.ndarray) -> None:
        """Driven vehicles that crashed, left the road or reached their goal leave SUMO."""
        driven = live[self.state[live] == DRIVEN]
        if self.dynamic and driven.size:
            own = driven[~self.sumo_driven[driven]]
            hit = np.zeros(self.n, bool)
            kernels.box_collisions(own, self.ego.row, table.z, table.u, table.length, table.width, hit)
            ev[:, COLLISION] |= hit
            surface = np.ones(self.n, np.uint8)
            raster = self.core.raster
            kernels.map_lookup(raster.codes, raster.origin, raster.resolution, raster.pitch, self.ego.z, own, surface)
            ev[own, OFF_ROAD] = surface[own] == 0
        ended = np.zeros(self.n, bool)
        ended[driven] = ev[driven][:, [COLLISION, OFF_ROAD]].any(axis=1) | (
            ev[driven, REACHED_GOAL] & self.has_goal[driven])
        for name, idx in (("collision", COLLISION), ("off_road", OFF_ROAD)):
            self.stats[name] += int(ev[driven, idx].sum())
        self.stats["reached_goal"] += int((ev[driven, REACHED_GOAL] & self.has_goal[driven]).sum())
        happened = np.flatnonzero(ev[:, _OUTCOME_EVENTS].any(axis=1))
        self.last_events = {**self._gone, **{self.ids[s]: [EVENTS[i] for i in np.flatnonzero(ev[s])]
                                             for s in happened.tolist() if self.ids[s] is not None}}
        for s in np.flatnonzero(ended).tolist():
            self.sim.remove(self.ids[s])
            self._free(s)

    def _decide(self, table: VehicleTable, ev: np.ndarray) -> None:
        """One `act` call per zoo agent for all its vehicles (observed and driven)."""
        live = np.flatnonzero((self.state != FREE) & (self.ego.row >= 0))
        if not live.size:
            return
        obs = self._observe(table, live, ev)
        for k, agent in enumerate(self.agents):
            slots = self.agent_slots[k]
            slots = slots[(self.state[slots] != FREE) & (self.ego.row[slots] >= 0)]
            if not slots.size or agent.sumo_driven:
                continue
            actions = agent.act(_take(obs, slots))
            names = [self.ids[s] for s in slots.tolist()]
            everyone = np.ones(slots.size, bool)
            try:
                if self.dynamic:
                    actions = check_box_actions(actions, everyone, names, self.core.action_space)
                else:
                    actions = check_lane_actions(actions, everyone, names)
            except ValueError as exc:
                raise ValueError(f"zoo agent {agent.name!r} driving social vehicles: {exc}") from None
            self.pending[slots] = actions

    def _observe(self, table: VehicleTable, live: np.ndarray, ev: np.ndarray) -> dict:
        return obs_lib.observe(self.kinds, self.config, self.ego, live, table, ev, self.library, self.core.raster,
                               self.path_of)

    # -- reporting -------------------------------------------------------------------
    def vehicles(self) -> dict[str, str]:
        """Vehicle id -> "observed" or "driven", for every social vehicle now."""
        names = {OBSERVED: "observed", DRIVEN: "driven"}
        return {self.ids[s]: names[int(self.state[s])] for s in np.flatnonzero(self.state != FREE).tolist()}

    def summary(self) -> dict:
        """This episode's counts (captured, released, driven_steps, max_driven, and the
        outcomes of driven vehicles: collision, off_road, reached_goal, lost), the vehicles
        now held, and the events of the last step by vehicle."""
        v = self.vehicles()
        return {**self.stats, "observed": sum(x == "observed" for x in v.values()),
                "driven": sum(x == "driven" for x in v.values()), "vehicles": v,
                "events": dict(self.last_events)}
