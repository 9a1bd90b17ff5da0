"""The driving core: N egos in one SUMO simulation, stepped with arrays.

`DrivingCore.step(actions)` takes an (n_agents,) action array and returns a `CoreStep` of
(n_agents, ...) arrays. It knows nothing of PettingZoo, Gymnasium or TorchRL; the views in
`marl_drive.envs` wrap it.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import repeat
from typing import TYPE_CHECKING

import numpy as np

from ...scenarios.spec import EGO_TYPE, BuiltScenario
from . import kernels
from . import observations as obs_lib
from .actions import DYNAMIC_ACTIONS, action_space, check_box_actions, check_lane_actions, make_controller
from .events import COLLISION, EVENTS, LOST, MAX_STEPS, OFF_ROAD, REACHED_GOAL, done_masks, terminating_mask
from .observations import EgoState
from .rewards import Reward, StepContext
from .roadmap import RoadMap
from .raster import MapRaster, render_scene
from .sim import Sim, SimulationError, StepReport, TraCIException, VehicleTable
from .social import SocialFleet

if TYPE_CHECKING:
    from ..config import EnvConfig

SUMO_DRIVER_MODES = (31, 1621)  # speed mode: every safety check; lane changes: SUMO's default
_INSERT_TRIES = 20  # SUMO steps to wait for all egos to be inserted at reset
_PROJECTION_WINDOW = 20  # route path points searched around the last progress


@dataclass
class CoreStep:
    """One step's outcome, every array with a leading n_agents axis."""

    obs: dict  # kind -> array or dict of arrays
    reward: np.ndarray  # (n,) float32, 0 for egos done before this step
    terminated: np.ndarray  # (n,) bool, True only on the step an ego terminates
    truncated: np.ndarray  # (n,) bool
    events: np.ndarray  # (n, len(EVENTS)) bool
    active: np.ndarray  # (n,) bool: egos that were live during this step
    alive: np.ndarray  # (n,) bool: egos still live after it


class DrivingCore:
    def __init__(self, built: BuiltScenario, config: EnvConfig):
        if len(built.missions) != config.n_agents:
            raise ValueError(f"scenario {built.name!r} gave {len(built.missions)} missions "
                             f"for {config.n_agents} agents")
        self.built, self.config = built, config
        self.n = config.n_agents
        self.agent_ids = [f"ego_{i}" for i in range(self.n)]
        self.dt = built.step_length * built.action_repeat
        self.map = RoadMap(built.net_file)
        self.paths = self.map.route_paths([m.route for m in built.missions], config.waypoint_spacing)
        # route offsets padded to arrays, so progress is a vectorised lookup
        longest = max(len(m.route) for m in built.missions)
        self._offsets = np.zeros((self.n, longest + 1))
        self._edge_len = np.zeros((self.n, longest))
        for a, (off, elen) in enumerate(zip(self.paths.offsets, self.paths.edge_length)):
            self._offsets[a, : len(off)] = off
            self._offsets[a, len(off):] = off[-1]
            self._edge_len[a, : len(elen)] = elen
        self.goal_progress = np.array([
            self.paths.offsets[a][-2] + m.goal_pos if m.goal_pos is not None else self.paths.length[a]
            for a, m in enumerate(built.missions)])
        self.has_goal = np.array([m.goal_pos is not None for m in built.missions])
        self.observation_space = obs_lib.spaces(config.observations, config.neighbors, config.waypoints,
                                                config.occupancy_size, config.rgb_size)
        self.action_space = action_space(config.action, config.max_steering_rate)
        self.dynamic = config.action in DYNAMIC_ACTIONS  # egos moved by our bicycle model
        self.terminating = terminating_mask(config.done_on)
        self.reward = Reward(config.reward_weights, config.reward_terms, len(EVENTS))
        self.sim = Sim(self._sumo_args())
        self.raster = None  # the static map raster, drawn when first needed
        if self.dynamic or set(config.observations) & {"occupancy_grid", "drivable_area", "top_down_rgb"}:
            self.raster = self._make_raster()
        self.controller = make_controller(self.sim, self.agent_ids, config, built, self.dt)
        # vehicles zoo agents drive: taken over in bubbles, or placed by the scenario
        self.social = SocialFleet(self) if config.bubbles or config.social_agents else None
        self._seeds = np.random.default_rng(config.seed)
        self._first_seed = config.seed
        self.ego = EgoState.zeros(self.n)
        self.alive = np.zeros(self.n, bool)
        self.sumo_driven = np.zeros(self.n, bool)  # egos SUMO's own models drive; actions ignored
        self._no_flags = np.zeros(self.n, bool)
        self._all_slots = np.arange(self.n)
        self.steps = 0
        self.episode_seed: int | None = None

    def _make_raster(self) -> MapRaster:
        c = self.config
        return MapRaster(self.map.net, c.map_resolution, marking_width=max(0.15, c.rgb_resolution))

    def _sumo_args(self) -> list[str]:
        b, c = self.built, self.config
        args = ["-n", str(b.net_file), "-r", ",".join(str(p) for p in b.route_files),
                "--step-length", repr(b.step_length), "--no-step-log", "true",
                "--no-warnings", "true", "--duration-log.disable", "true",
                "--collision.action", "warn", "--collision.mingap-factor", "0",
                "--collision.check-junctions", "true",
                "--time-to-teleport", repr(float(c.time_to_teleport))]
        if c.lane_change_duration > 0:
            args += ["--lanechange.duration", repr(float(c.lane_change_duration))]
        return args + list(b.sumo_args) + list(c.sumo_args)

    # -- episode ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> CoreStep:
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        elif self._first_seed is not None:
            seed = self._first_seed
        else:
            seed = int(self._seeds.integers(2**31 - 1))
        self._first_seed = None
        self.episode_seed = int(seed) % (2**31 - 1)
        self.alive[:] = False  # until the new episode is fully set up
        self.sim.reset(self.episode_seed)
        # egos we move ourselves take every command as given
        own_modes = (0, 0) if self.dynamic else self.config.sumo_modes
        for vid, m, by_sumo in zip(self.agent_ids, self.built.missions, self.sumo_driven):
            speed_mode, lc_mode = SUMO_DRIVER_MODES if by_sumo else own_modes
            try:
                self.sim.add_vehicle(vid, m.route, type_id=EGO_TYPE, lane=m.start_lane, pos=m.start_pos,
                                     speed=m.start_speed, speed_mode=speed_mode, lane_change_mode=lc_mode)
            except TraCIException as exc:
                raise SimulationError(f"could not add {vid} with mission {m}: {exc}") from exc
        expected = self.agent_ids + (self.social.add_placed(self.episode_seed) if self.social else [])
        for _ in range(_INSERT_TRIES):
            self.sim.step(1)
            table = self.sim.read_table()
            missing = [v for v in expected if v not in table.row]
            if not missing:
                break
        else:
            raise SimulationError(
                f"SUMO could not insert {missing} in scenario {self.built.name!r} within "
                f"{_INSERT_TRIES} steps: their start positions are blocked; check the missions' "
                "start_lane/start_pos")
        self.ego = EgoState.zeros(self.n)
        self.alive = np.ones(self.n, bool)
        self.steps = 0
        self._anchor_z = np.full(self.n, np.inf, complex)  # set on the first reading
        self._anchor_t = np.full(self.n, self.sim.time())
        self._read_egos(table, self.alive, np.zeros((self.n, len(EVENTS)), bool), init=True)
        self.controller.reset(self.ego)
        if self.social:
            self.social.start(table)
        events = np.zeros((self.n, len(EVENTS)), bool)
        zeros = np.zeros(self.n, bool)
        return CoreStep(self._observe(table, events), np.zeros(self.n, np.float32), zeros, zeros.copy(),
                        events, zeros.copy(), self.alive.copy())

    def step(self, actions) -> CoreStep:
        if not self.sim.running:
            raise RuntimeError("call reset() before step(): the simulation is not running")
        active = self.alive.copy()
        if not active.any():
            raise RuntimeError("every ego is done; call reset() to start a new episode")
        acts, failed, report = self._act(actions, active)
        self.steps += 1
        table = self.sim.read_table()
        prev_progress, prev_speed = self.ego.progress.copy(), self.ego.speed.copy()
        ev = np.zeros((self.n, len(EVENTS)), bool)
        present = self._read_egos(table, active, ev)
        if self.dynamic:  # our own geometry decides, not SUMO's lagging reports
            collided = self._free_ego_update(table, present, prev_speed, ev)
        else:
            collided = self._flag(report.collided)
        arrived = self._flag(report.arrived) & active
        if arrived.any():  # SUMO removed them at the end of their route
            self.ego.progress[arrived] = self.paths.length[arrived]
            self.ego.distance_to_goal[arrived] = 0.0
            ev[arrived, REACHED_GOAL] = True
        ev[:, COLLISION] = collided
        ev[:, LOST] = (active & ~present & ~arrived & ~collided) | failed | self._flag(report.teleported)
        if self.steps >= self.built.episode_steps:
            ev[:, MAX_STEPS] = True
        ev &= active[:, None]

        terminated, truncated = done_masks(ev, self.terminating)
        ctx = StepContext(self.ego, table, ev, self.ego.progress - prev_progress, active, acts, self.dt)
        reward = self.reward(ctx)
        obs = self._observe(table, ev)
        if self.social:  # after the egos' update: a bubble may follow an ego
            self.social.update(table, report)
        done = terminated | truncated
        self.alive &= ~done
        for i in np.flatnonzero(done & present):
            self.sim.remove(self.agent_ids[i])
        return CoreStep(obs, reward, terminated, truncated, ev, active, self.alive.copy())

    def set_sumo_driven(self, mask) -> None:
        """Hand the egos where `mask` (n,) is True to SUMO's own car-following and lane-change
        models (speed mode 31, lane-change mode 1621, no speed command), driving their route
        to the goal; their actions are ignored from now on, across resets, until handed back
        (False: the env's own modes and controller again). Live egos change at once."""
        mask = np.asarray(mask, bool)
        if mask.shape != (self.n,):
            raise ValueError(f"set_sumo_driven: expected a ({self.n},) bool mask (one per ego slot), "
                             f"got shape {mask.shape}")
        changed = mask != self.sumo_driven
        self.sumo_driven = mask.copy()
        if not self.sim.running:
            return
        for i in np.flatnonzero(changed & self.alive).tolist():
            modes = SUMO_DRIVER_MODES if mask[i] else ((0, 0) if self.dynamic else self.config.sumo_modes)
            self.sim.set_modes(self.agent_ids[i], *modes)
        if not self.dynamic:
            self.controller.reset(self.ego)  # no stale speed commands

    def social_stats(self) -> dict:
        """Social vehicles this episode, apart from the egos (empty without bubbles or social
        agents): counts of vehicles captured / handed back, driven vehicle-steps, the most
        driven at once, the outcomes of driven vehicles (collision, off_road, reached_goal,
        lost), the vehicles held now ({id: "observed" | "driven"}) and the last step's events
        by vehicle id."""
        return self.social.summary() if self.social else {}

    def render(self, max_size: int = 800) -> np.ndarray:
        """An RGB image (H, W, 3) of the whole scene: the map, all vehicles, egos with ids."""
        if not self.sim.running:
            raise RuntimeError("call reset() before render(): the simulation is not running")
        if self.raster is None:
            self.raster = self._make_raster()
        table = self.sim.read_table()
        egos = {v: table.row[v] for v in self.agent_ids if v in table.row}
        return render_scene(self.raster, table, egos, max_size)

    def close(self) -> None:
        self.sim.close()

    # -- internals -------------------------------------------------------------------
    def _act(self, actions, active: np.ndarray):
        """Validate and apply the actions, advance SUMO; returns (actions, refused, report)."""
        driven = active & ~self.sumo_driven  # SUMO drives the others
        if not self.dynamic:
            acts = check_lane_actions(actions, driven, self.agent_ids)
            failed = self.controller.apply(acts, driven, self.ego.speed, self.ego.speed_limit)
            if self.social:
                self.social.apply()
            return acts, failed, self.sim.step(self.built.action_repeat)
        acts = check_box_actions(actions, driven, self.agent_ids, self.action_space)
        failed = np.zeros(self.n, bool)
        report = StepReport(set(), set(), set())
        for _ in range(self.built.action_repeat):  # placed in SUMO once per SUMO step
            failed |= self.controller.apply(acts, driven & ~failed)
            if self.social:
                self.social.apply()
            report.update(self.sim.step(1))
        return acts, failed, report

    def _free_ego_update(self, table: VehicleTable, present: np.ndarray, prev_speed: np.ndarray,
                         events: np.ndarray) -> np.ndarray:
        """Collisions (oriented boxes) and off-road (map raster) of egos we move ourselves,
        and the state SUMO does not know; returns the (n,) collision flags."""
        live, e, raster = self._live, self.ego, self.raster
        collided = np.zeros(self.n, bool)
        kernels.box_collisions(live, e.row, table.z, table.u, table.length, table.width, collided)
        surface = np.ones(self.n, np.uint8)
        kernels.map_lookup(raster.codes, raster.origin, raster.resolution, e.z, live, surface)
        events[:, OFF_ROAD] = present & (surface == 0)
        e.accel[live] = (e.speed[live] - prev_speed[live]) / self.dt
        by_sumo = np.zeros(self.n, bool)
        by_sumo[live] = self.sumo_driven[live]
        if by_sumo.any():  # the bicycle state follows what SUMO did
            self.controller.sync(by_sumo, e.z, e.heading, e.speed)
        e.steering[live] = self.controller.steer[live]
        return collided

    def _flag(self, vehicle_ids: set) -> np.ndarray:
        """(n,) bool: which ego slots are in `vehicle_ids`."""
        if not vehicle_ids:
            return self._no_flags
        return np.fromiter((v in vehicle_ids for v in self.agent_ids), bool, self.n)

    def _read_egos(self, table: VehicleTable, active: np.ndarray, events: np.ndarray,
                   init: bool = False) -> np.ndarray:
        """Update ego state from SUMO for live egos, flag their geometric events in `events`;
        returns which of them are present in SUMO."""
        rows = np.fromiter(map(table.row.get, self.agent_ids, repeat(-1)), np.int64, self.n)
        present = active & (rows >= 0)
        e, m, p = self.ego, self.map, self.paths
        if present.all():
            live, ids = self._all_slots, self.agent_ids
        else:
            live = np.flatnonzero(present)
            ids = [self.agent_ids[i] for i in live]
        e.row[:] = np.where(present, rows, -1)
        r = self.sim.read_egos(ids, m.lane_row)
        if self.dynamic and not init and live.size:  # SUMO may remap a free ego's route: project
            front = table.z[rows] + 0.5 * table.length[rows] * table.u[rows]  # like SUMO's lane position
            kernels.project_progress(p.points, p.n_points, p.spacing, front, live, self._all_slots,
                                     e.progress, _PROJECTION_WINDOW)
        kernels.update_egos(
            live, self._all_slots, rows, table.z, table.u, table.heading, table.speed,
            r.lane_row, r.lane_index, r.lane_pos, r.lateral, r.route_index, r.accel,
            m.lane_speed, m.lane_internal, m.lane_edge, m.lane_junction_offset,
            p.on_route, self._offsets, self._edge_len, p.track_of,
            self.goal_progress, self.has_goal, p.points, p.n_points, p.spacing, self.dt, np.full(self.n, init),
            self.sim.time(), np.full(self.n, self.dynamic and not init), self.config.not_moving_distance,
            self.config.not_moving_seconds,
            e.z, e.u, e.heading, e.speed, e.accel, e.yaw_rate, e.lane_index, e.tracks, e.lateral,
            e.speed_limit, e.progress, e.distance_to_goal, self._anchor_z, self._anchor_t, events)
        self._live = live
        return present

    def _observe(self, table: VehicleTable, events: np.ndarray) -> dict:
        return obs_lib.observe(self.config.observations, self.config, self.ego, self._live, table, events,
                               self.paths, self.raster)
