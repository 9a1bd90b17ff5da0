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

This module holds the fleet: its slots, episodes, reading and the agents' actions; the slot
states (capture, take over, hand back) are in `social_capture`, the zone geometry in
`bubbles`, the routes in `social_routes`, outcomes and counts in `social_outcomes`. The zoo
agents are handed in (`make_core` makes them): the core never imports the zoo.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import pairwise, repeat
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ...constants import OBSERVATION_KINDS
from ...scenarios.spec import EGO_TYPE
from . import observations as obs_lib
from . import social_outcomes as outcomes
from .actions import SUMO_DRIVER_MODES, check_box_actions, check_lane_actions, make_controller
from .bubbles import Bubbles
from .events import EVENTS, REACHED_GOAL
from .observations import EgoState, needs_raster
from .sim import SimulationError, TraCIException, VehicleTable
from .social_capture import DRIVEN, FREE, OBSERVED, BubbleTransitions
from .social_outcomes import OUTCOMES  # noqa: F401  (re-exported)
from .social_routes import FleetRoutes
from .tracking import project_fronts, update_state

if TYPE_CHECKING:
    from .core import DrivingCore

SOCIAL_PREFIX = "social_"  # ids of the vehicles placed for social agents
MAX_CAPTURED_ROUTES = 256  # distinct routes of captured vehicles kept across episodes


class SocialAgent(Protocol):
    """What the fleet uses of an agent driving social vehicles (`marl_drive.zoo.ZooAgent` has it)."""

    name: str
    sumo_driven: bool  # True: the agent leaves driving to SUMO (its actions are not applied)
    observations: Sequence[str]  # the observation kinds its act() reads

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs: Mapping) -> np.ndarray: ...


def _take(obs: dict, idx: np.ndarray) -> dict:
    return {k: _take(v, idx) if isinstance(v, dict) else v[idx] for k, v in obs.items()}


class SocialFleet(BubbleTransitions):
    """The social vehicles of one `DrivingCore` (see the module docstring); `agents` maps each
    zoo name of the config's bubbles and social agents to its agent."""

    def __init__(self, core: DrivingCore, agents: Mapping[str, SocialAgent]):
        c = self.config = core.config
        self.core, self.sim = core, core.sim
        self.dynamic = core.dynamic
        self.bubbles = Bubbles(c.bubbles, core.agent_ids)
        # slot blocks: each bubble's capacity, then each social agent group's count
        sizes = [b.capacity for b in c.bubbles] + [g.count for g in c.social_agents]
        starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        self.n = n = int(starts[-1])
        self.block = [(int(a), int(b)) for a, b in pairwise(starts)]
        nb = len(c.bubbles)
        self.owner = np.full(n, -1, np.int64)  # bubble of each slot; -1: placed vehicles
        for b in range(nb):
            self.owner[slice(*self.block[b])] = b
        self._set_agents(agents, [b.agent for b in c.bubbles] + [g.agent for g in c.social_agents])
        if needs_raster(self.kinds, self.dynamic) and core.raster is None:
            core.raster = core._make_raster()
        # state of the slots, laid out like the egos'
        self.placed = [(f"{SOCIAL_PREFIX}{i}", m) for i, m in enumerate(core.built.social_missions)]
        self.routes = FleetRoutes(self.sim, core.map, c.waypoint_spacing, [m.route for _, m in self.placed])
        self.placed_slots = np.concatenate([np.arange(*blk) for blk in self.block[nb:]] or [np.zeros(0, np.int64)])
        self.ids: list = [None] * n
        self.state = np.zeros(n, np.int8)
        self.ego = EgoState.zeros(n, c.junction_foes)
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
        self.controller = make_controller(self.sim, self.ids, c, core.built, core.dt)
        self.pending = np.zeros((n, 3)) if self.dynamic else np.zeros(n, np.int64)
        self.controller.ids = self.ids  # the controller follows the slots' vehicles
        self.own_modes = (0, 0) if self.dynamic else c.social_modes  # their own safety level, not the egos'
        self.last_events: dict[str, list[str]] = {}
        self.stats = outcomes.zero_stats()

    def _set_agents(self, agents: Mapping[str, SocialAgent], block_names: list[str]) -> None:
        """One zoo agent per distinct name (in order of appearance), for all its blocks."""
        names = list(dict.fromkeys(block_names))
        missing = [name for name in names if name not in agents]
        if missing:
            raise ValueError(
                f"social_agents has no agent for the zoo name(s) {missing} of the config's bubbles / "
                f"social_agents (it has {sorted(agents)}); marl_drive.envs.make_core makes them"
            )
        self.agents = [agents[name] for name in names]
        self.agent_of = np.zeros(self.n, np.int64)
        for (a, b), name in zip(self.block, block_names, strict=True):
            self.agent_of[a:b] = names.index(name)
        self.agent_slots = [np.flatnonzero(self.agent_of == k) for k in range(len(names))]
        self.sumo_driven = (
            np.array([bool(a.sumo_driven) for a in self.agents])[self.agent_of] if self.n else np.zeros(0, bool)
        )
        kinds = {k for a in self.agents for k in a.observations} or {"ego"}
        self.kinds = [k for k in OBSERVATION_KINDS if k in kinds]
        # the next traffic light is read from SUMO only when an agent observes it
        self._signal_range = self.config.signal_range if "signals" in kinds else None
        self._foes = (self.config.junction_foes, self.config.junction_range) if "junction_foes" in kinds else None

    @property
    def library(self):
        """The route paths of the slots (rows: `path_of`)."""
        return self.routes.library

    @property
    def n_placed_routes(self) -> int:
        return self.routes.n_placed

    # -- episode ---------------------------------------------------------------------
    def add_placed(self, seed: int) -> list[str]:
        """Add the placed social vehicles to SUMO (at reset, with the egos); returns their ids."""
        self.ids[:] = [None] * self.n
        self.state[:] = FREE
        self.fresh[:] = False
        self.cooldown.clear()
        self.last_events = {}
        self.stats = outcomes.zero_stats()
        self.routes.forget_captured(MAX_CAPTURED_ROUTES)  # no captured vehicle uses a row now
        for k, agent in enumerate(self.agents):
            agent.reset(None if seed is None else (int(seed) + 7919 * (k + 1)) % (2**31 - 1))
        for s, (vid, m) in zip(self.placed_slots.tolist(), self.placed, strict=True):
            modes = SUMO_DRIVER_MODES if self.sumo_driven[s] else self.own_modes
            try:
                self.sim.add_vehicle(
                    vid,
                    m.route,
                    type_id=EGO_TYPE,
                    lane=m.start_lane,
                    pos=m.start_pos,
                    speed=m.start_speed,
                    speed_mode=modes[0],
                    lane_change_mode=modes[1],
                )
            except TraCIException as exc:
                raise SimulationError(f"could not add social vehicle {vid} with mission {m}: {exc}") from exc
        return [vid for vid, _ in self.placed]

    def start(self, table: VehicleTable) -> None:
        """After the reset's insertion: the placed vehicles take their slots."""
        paths = self.library
        for (vid, m), s, row in zip(self.placed, self.placed_slots.tolist(), self.routes.placed_rows, strict=True):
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
        ev = np.zeros((self.n, len(EVENTS)), bool)
        gone: dict[str, list[str]] = {}  # events of vehicles whose slots this update frees
        rows = self._rows(table)
        if report is not None:
            self._sumo_outcomes(report, rows, ev, gone)
        if len(self.bubbles):
            self._bubbles(table, rows, ev)
        live = np.flatnonzero((self.state != FREE) & (rows >= 0))
        self._read(table, rows, live, ev)
        self._outcomes(table, live, ev, gone)
        count = int((self.state == DRIVEN).sum())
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

    def _sumo_outcomes(self, report, rows: np.ndarray, ev: np.ndarray, gone: dict) -> None:
        """Vehicles SUMO reports arrived, teleported or that vanished leave their slots."""
        slots = np.flatnonzero(self.state != FREE)
        if not slots.size:
            return
        left, teleported = outcomes.sumo_outcomes(
            self.ids, slots, rows, self.state == DRIVEN, report, self.dynamic, ev, self.stats
        )
        for s, jumped in zip(left.tolist(), teleported.tolist(), strict=True):
            gone[self.ids[s]] = outcomes.event_names(ev[s])
            if jumped and self.state[s] == DRIVEN and rows[s] >= 0:
                self._hand_back(s, force=True)  # SUMO teleports it: its own again
            self._free(s)
            rows[s] = -1

    def _outcomes(self, table: VehicleTable, live: np.ndarray, ev: np.ndarray, gone: dict) -> None:
        """Driven vehicles that crashed, left the road or reached their goal leave SUMO; those
        SUMO drives (sumo-v0) are treated as outside a bubble: after a crash SUMO keeps them
        (`--collision.action warn`), so they only leave their slots."""
        driven = live[self.state[live] == DRIVEN]
        own = driven[~self.sumo_driven[driven]] if self.dynamic else None
        ended = outcomes.own_outcomes(driven, own, self.has_goal, self.ego, table, self.core.raster, ev, self.stats)
        self.last_events = {**gone, **outcomes.events_by_vehicle(self.ids, ev)}
        for s in np.flatnonzero(ended).tolist():
            if self.sumo_driven[s] and not ev[s, REACHED_GOAL]:
                self._hand_back(s)  # nothing to restore: SUMO drove it all along
                if self.owner[s] >= 0:
                    self.cooldown[self.ids[s]] = int(self.owner[s])
            else:
                self.sim.remove(self.ids[s])
            self._free(s)

    # -- state, observations, actions ------------------------------------------------
    def _read(self, table: VehicleTable, rows: np.ndarray, live: np.ndarray, ev: np.ndarray) -> None:
        e, p = self.ego, self.library
        e.row[:] = -1
        e.row[live] = rows[live]
        if not live.size:
            return
        r = self.sim.read_egos(
            [self.ids[s] for s in live.tolist()], self.core.map.lane_row, self._signal_range, self._foes
        )
        init = self.fresh.copy()
        given = np.zeros(self.n, bool)
        if self.dynamic:  # vehicles we move: progress from their position (SUMO may remap routes)
            given = (self.state == DRIVEN) & ~self.sumo_driven & ~init
            moved = live[given[live]]
            if moved.size:
                project_fronts(p, table, rows, moved, self.path_of, e.progress)
        update_state(
            e,
            live,
            rows,
            table,
            r,
            self.core.map,
            p,
            p.offsets,
            p.edge_len,
            self.path_of,
            self.goal_progress,
            self.has_goal,
            self.anchor_z,
            self.anchor_t,
            dt=self.core.dt,
            now=self.sim.time(),
            init=init,
            given=given,
            config=self.config,
            events=ev,
        )
        self.fresh[live] = False
        if self.dynamic:
            by_sumo = np.zeros(self.n, bool)  # SUMO drives these: the bicycle state follows it
            by_sumo[live] = (self.state[live] == OBSERVED) | self.sumo_driven[live] | init[live] | self._sync[live]
            self.controller.sync(by_sumo, e.z, e.heading, e.speed)
            self._sync[:] = False
            e.steering[live] = self.controller.steer[live]

    def _decide(self, table: VehicleTable, ev: np.ndarray) -> None:
        """One `act` call per zoo agent for all its vehicles (observed and driven)."""
        live = np.flatnonzero((self.state != FREE) & (self.ego.row >= 0))
        if not live.size:
            return
        obs = obs_lib.observe(
            self.kinds, self.config, self.ego, live, table, ev, self.library, self.core.raster, self.path_of
        )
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

    # -- reporting -------------------------------------------------------------------
    def vehicles(self) -> dict[str, str]:
        """Vehicle id -> "observed" or "driven", for every social vehicle now."""
        names = {OBSERVED: "observed", DRIVEN: "driven"}
        return {self.ids[s]: names[int(self.state[s])] for s in np.flatnonzero(self.state != FREE).tolist()}

    def summary(self) -> dict:
        """This episode's counts (captured, released, driven_steps, max_driven, and the
        outcomes of driven vehicles: collision, off_road, reached_goal, lost), the vehicles
        now held, and the events of the last step by vehicle."""
        return outcomes.summary(self.stats, self.vehicles(), self.last_events)
