"""The driving core: N egos in one SUMO simulation, stepped with arrays.

`DrivingCore.step(actions)` takes an (n_agents,) action array and returns a `CoreStep` of
(n_agents, ...) arrays. It knows nothing of PettingZoo, Gymnasium or TorchRL; the views in
`marl_drive.envs` wrap it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import repeat
from typing import TYPE_CHECKING

import numpy as np

from ...scenarios.scenes import Scenes, replicate
from ...scenarios.spec import EGO_TYPE, BuiltScenario
from . import kernels
from . import observations as obs_lib
from .actions import (
    DYNAMIC_ACTIONS,
    SUMO_DRIVER_MODES,
    action_space,
    agent_interface,
    check_box_actions,
    check_lane_actions,
    make_controller,
)
from .events import EVENTS, OFF_ROAD, TRUNCATING, terminating_mask
from .observations import EgoState, needs_raster
from .raster import MapRaster, render_scene
from .rewards import Reward, StepContext
from .roadmap import RoadMap
from .sim import Sim, SimulationError, StepReport, TraCIException, VehicleTable
from .social import SocialAgent, SocialFleet
from .tracking import collisions_and_off_road, project_fronts, update_state

if TYPE_CHECKING:
    from ..config import EnvConfig

_INITIAL_DEPART = 1.0  # seconds: route-file vehicles departing by then start each episode
_INSERT_TRIES = 20  # SUMO steps to wait for all egos to be inserted at reset


def scene_gap(config) -> float:
    """Metres of empty ground between two scenes: more than anything an ego observes reaches."""
    reach = max(
        config.neighbor_radius,
        config.occupancy_size * config.occupancy_resolution,
        config.rgb_size * config.rgb_resolution,
        config.waypoints * config.waypoint_spacing,
    )
    return max(300.0, 4.0 * reach)


@dataclass
class CoreStep:
    """One step's outcome, every array with a leading slot axis (num_envs * n_agents slots,
    scene-major: slot k * n_agents + i is ego i of scene k)."""

    obs: dict  # kind -> array or dict of arrays
    reward: np.ndarray  # (n,) float32, 0 for egos done before this step
    terminated: np.ndarray  # (n,) bool, True only on the step an ego terminates
    truncated: np.ndarray  # (n,) bool
    events: np.ndarray  # (n, len(EVENTS)) bool
    active: np.ndarray  # (n,) bool: egos that were live during this step
    alive: np.ndarray  # (n,) bool: egos live after it (they act next)


class DrivingCore:
    """`num_envs` scenes of `n_agents` egos each, in one SUMO simulation.

    Each scene is a copy of the scenario's network (`marl_drive.scenarios.scenes`) with its
    own traffic, egos and episode clock. Slots are scene-major. A scene's episode ends when
    all its egos are done (with `respawn`, at its time limit); `reset_scenes` restarts
    finished scenes alone while the others go on, and `reset` restarts the whole
    simulation. An ego added during the simulation (a scene reset, a respawn) is inserted
    by SUMO in the next step: its slot is not live (`alive` False) until then.

    With bubbles or social agents in `config`, `social_agents` maps each of their zoo names
    to its agent (an object with `act`, `reset`, `observations`, `sumo_driven`, `name`):
    `marl_drive.envs.make_core` makes them; the core never imports the zoo.
    """

    def __init__(
        self,
        built: BuiltScenario,
        config: EnvConfig,
        scenes: Scenes | None = None,
        social_agents: Mapping[str, SocialAgent] | None = None,
    ):
        if len(built.missions) != config.n_agents:
            raise ValueError(
                f"scenario {built.name!r} gave {len(built.missions)} missions for {config.n_agents} agents"
            )
        has_social = bool(config.bubbles or config.social_agents)
        if has_social and social_agents is None:
            raise ValueError(
                "this config has bubbles or social agents, but no zoo agents were handed to "
                "DrivingCore: build the core with marl_drive.envs.make_core(...), which makes "
                "them (or pass social_agents={zoo name: agent})"
            )
        if scenes is None:
            scenes = replicate(built, config.num_envs, scene_gap(config))
        self.source, self.scenes = built, scenes
        self.built = built = scenes.built  # the simulated network: every scene
        self.config = config
        self.num_envs, self.n_agents = K, N = scenes.count, config.n_agents
        self.n = K * N
        self.scene = np.repeat(np.arange(K), N)  # scene of each slot
        self.agent_ids = [f"{scenes.prefixes[k]}ego_{i}" for k in range(K) for i in range(N)]  # SUMO ids
        self._slot_of = {vid: s for s, vid in enumerate(self.agent_ids)}
        self.dt = built.step_length * built.action_repeat
        self.map = RoadMap(built.net_file)
        self.paths = self.map.route_paths([m.route for m in built.missions], config.waypoint_spacing)
        # route offsets padded to arrays, so progress is a vectorised lookup (one row per mission)
        rows = len(built.missions)
        longest = max(len(m.route) for m in built.missions)
        self._offsets = np.zeros((rows, longest + 1))
        self._edge_len = np.zeros((rows, longest))
        for a, (off, elen) in enumerate(zip(self.paths.offsets, self.paths.edge_length, strict=True)):
            self._offsets[a, : len(off)] = off
            self._offsets[a, len(off) :] = off[-1]
            self._edge_len[a, : len(elen)] = elen
        self._path_goal = np.array(
            [
                self.paths.offsets[a][-2] + m.goal_pos if m.goal_pos is not None else self.paths.length[a]
                for a, m in enumerate(built.missions)
            ]
        )
        self._path_has_goal = np.array([m.goal_pos is not None for m in built.missions])
        self.path_of = np.arange(self.n)  # the mission (path row) each slot drives now
        self.goal_progress = self._path_goal.copy()
        self.has_goal = self._path_has_goal.copy()
        self.scene_dx = scenes.pitch * self.scene  # x shift of each slot's scene
        # the next traffic light is read from SUMO only when observed
        self._signal_range = config.signal_range if "signals" in config.observations else None
        self._time_left = "time_left" in config.observations
        self._foes = (config.junction_foes, config.junction_range) if "junction_foes" in config.observations else None
        self.observation_space = obs_lib.spaces(
            config.observations,
            config.neighbors,
            config.waypoints,
            config.occupancy_size,
            config.rgb_size,
            config.junction_foes,
        )
        self.action_space = action_space(config.action, config.max_steering_rate)
        self.dynamic = config.action in DYNAMIC_ACTIONS  # egos moved by our bicycle model
        self.terminating = terminating_mask(config.done_on)
        self.reward = Reward(config.reward_weights, config.reward_terms, len(EVENTS))
        self.respawn = bool(config.respawn)
        self.sim = Sim(self._sumo_args())
        self.raster = None  # the static map raster, drawn when first needed
        if needs_raster(config.observations, self.dynamic):
            self.raster = self._make_raster()
        self.controller = make_controller(self.sim, self.agent_ids, config, built, self.dt)
        # vehicles zoo agents drive: taken over in bubbles, or placed by the scenario
        self.social = SocialFleet(self, social_agents) if has_social and social_agents is not None else None
        self._seeds = np.random.default_rng(config.seed)
        self._first_seed = config.seed
        self._spawn_rng = np.random.default_rng(config.seed)
        self._spawn_failures = np.zeros(self.n, np.int64)  # respawns of each slot SUMO could not insert
        # a scene reset adds back the vehicles that start an episode (departing in its first
        # second); later departures of the route files keep SUMO's clock, shared by the scenes
        self._initial = [
            [v for v in vehicles if float(v.get("depart", 0.0)) <= _INITIAL_DEPART]
            for vehicles in scenes.initial_vehicles
        ]
        self.ego = EgoState.zeros(self.n, self.config.junction_foes)
        self.alive = np.zeros(self.n, bool)
        self.pending = np.zeros(self.n, bool)  # added to SUMO, waiting to be inserted
        self.waiting = np.zeros(self.n, bool)  # respawn: waiting for a free start
        self._pending_steps = np.zeros(self.n, np.int64)
        self.sumo_driven = np.zeros(self.n, bool)  # egos SUMO's own models drive; actions ignored
        self._no_flags = np.zeros(self.n, bool)
        self._all_slots = np.arange(self.n)
        self._live = np.zeros(0, np.int64)
        self._init = np.zeros(self.n, bool)
        self._given = np.zeros(self.n, bool)
        self.scene_steps = np.zeros(K, np.int64)  # env steps of each scene's episode
        self.scene_running = np.zeros(K, bool)  # the scene's episode is under way
        self.scene_over = np.zeros(K, bool)  # the scene's episode has ended; it waits for a reset
        self.episode_seed: int | None = None

    @property
    def steps(self) -> int:
        """Env steps of the current episode (of scene 0 when there are several)."""
        return int(self.scene_steps[0])

    def _make_raster(self) -> MapRaster:
        c = self.config
        net = RoadMap(self.source.net_file).net if self.num_envs > 1 else self.map.net
        return MapRaster(
            net,
            c.map_resolution,
            marking_width=max(0.15, c.rgb_resolution),
            pitch=self.scenes.pitch if self.num_envs > 1 else np.inf,
        )

    def _sumo_args(self) -> list[str]:
        b, c = self.built, self.config
        args = [
            "-n",
            str(b.net_file),
            "-r",
            ",".join(str(p) for p in b.route_files),
            "--step-length",
            repr(b.step_length),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--collision.action",
            "warn",
            "--collision.mingap-factor",
            "0",
            "--collision.check-junctions",
            "true",
            "--time-to-teleport",
            repr(float(c.time_to_teleport)),
        ]
        if c.lane_change_duration > 0:
            args += ["--lanechange.duration", repr(float(c.lane_change_duration))]
        return args + list(b.sumo_args) + list(c.sumo_args)

    # -- episode ---------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> CoreStep:
        """Restart the whole simulation (every scene) with `seed`."""
        if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool)):
            raise ValueError(f"reset(seed={seed!r}): seed must be an int or None")
        if seed is not None:
            seed = int(seed)
            self._seeds = np.random.default_rng(seed)
        elif self._first_seed is not None:
            seed = self._first_seed
        else:
            seed = int(self._seeds.integers(2**31 - 1))
        self._first_seed = None
        self.episode_seed = int(seed) % (2**31 - 1)
        self._spawn_rng = np.random.default_rng(self.episode_seed)
        self.alive[:] = self.pending[:] = self.waiting[:] = False  # until the new episode is set up
        self._spawn_failures[:] = 0
        self.sim.reset(self.episode_seed)
        self.path_of[:] = self._all_slots
        self._set_goals(self._all_slots)
        for s in range(self.n):
            self._add_ego(s)
        self.pending[:] = False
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
                "start_lane/start_pos"
            )
        self.ego = EgoState.zeros(self.n, self.config.junction_foes)
        self.alive = np.ones(self.n, bool)
        self.scene_steps[:] = 0
        self.scene_running[:] = True
        self.scene_over[:] = False
        self._anchor_z = np.full(self.n, np.inf, complex)  # set on the first reading
        self._anchor_t = np.full(self.n, self.sim.time())
        self._init[:] = True
        self._read_egos(table, self.alive, np.zeros((self.n, len(EVENTS)), bool))
        self._init[:] = False
        self.controller.reset(self.ego)
        if self.social:
            self.social.start(table)
        events = np.zeros((self.n, len(EVENTS)), bool)
        zeros = np.zeros(self.n, bool)
        return CoreStep(
            self._observe(table, events),
            np.zeros(self.n, np.float32),
            zeros,
            zeros.copy(),
            events,
            zeros.copy(),
            self.alive.copy(),
        )

    def reset_scenes(self, scenes) -> CoreStep:
        """Restart the episodes of `scenes` (indices, or a (num_envs,) bool mask) alone: their
        vehicles are removed and the initial ones added again, their traffic lights
        restarted and their egos given their missions; the other scenes go on untouched.
        SUMO inserts the new vehicles in the next step, so the restarted scenes' slots are
        not live in the returned outcome; their first observation comes with that step."""
        if not self.sim.running:
            raise RuntimeError("call reset() before reset_scenes(): the simulation is not running")
        scenes = np.asarray(scenes)
        scenes = np.flatnonzero(scenes) if scenes.dtype == bool else scenes.astype(np.int64).ravel()
        if scenes.size and (scenes.min() < 0 or scenes.max() >= self.num_envs):
            raise ValueError(f"reset_scenes: scene indices must be in 0..{self.num_envs - 1}, got {scenes.tolist()}")
        if self.social and scenes.size:
            raise NotImplementedError(
                "resetting one scene alone is not supported with bubbles or social agents; call reset()"
            )
        for k in scenes.tolist():
            self.sim.remove_vehicles(self.sim.scene_vehicles(self.scenes.prefixes[k]))
            self.sim.restart_lights(self.scenes.tls[k])
            slots = np.flatnonzero(self.scene == k)
            self.alive[slots] = self.waiting[slots] = False
            self._spawn_failures[slots] = 0
            self.path_of[slots] = slots
            self._set_goals(slots)
            for s in slots.tolist():  # egos first: SUMO inserts in the order vehicles were added
                self._add_ego(s)
            for entry in self._initial[k]:
                self.sim.add_background(entry)
            self.scene_steps[k] = 0
            self.scene_running[k] = False
            self.scene_over[k] = False
        return self._outcome_now()

    def _outcome_now(self) -> CoreStep:
        """The current observations (no step): for slots not live they are zeros."""
        table = self.sim.read_table()
        rows = np.fromiter(map(table.row.get, self.agent_ids, repeat(-1)), np.int64, self.n)
        self.ego.row[:] = np.where(self.alive & (rows >= 0), rows, -1)
        self._live = np.flatnonzero(self.ego.row >= 0)
        events = np.zeros((self.n, len(EVENTS)), bool)
        zeros = np.zeros(self.n, bool)
        return CoreStep(
            self._observe(table, events),
            np.zeros(self.n, np.float32),
            zeros,
            zeros.copy(),
            events,
            zeros.copy(),
            self.alive.copy(),
        )

    def _add_ego(self, s: int, pos=None, speed=None) -> None:
        """Add slot s's ego to SUMO on its mission (inserted at the next step), at the
        mission's start, or at SUMO departPos `pos` with departSpeed `speed`."""
        m = self.built.missions[self.path_of[s]]
        if pos is not None:
            m = dataclasses.replace(m, start_pos=pos, start_speed=speed)
        own_modes = (0, 0) if self.dynamic else self.config.sumo_modes  # we move dynamic egos ourselves
        speed_mode, lc_mode = SUMO_DRIVER_MODES if self.sumo_driven[s] else own_modes
        try:
            self.sim.add_vehicle(
                self.agent_ids[s],
                m.route,
                type_id=EGO_TYPE,
                lane=m.start_lane,
                pos=m.start_pos,
                speed=m.start_speed,
                speed_mode=speed_mode,
                lane_change_mode=lc_mode,
            )
        except TraCIException as exc:
            raise SimulationError(f"could not add {self.agent_ids[s]} with mission {m}: {exc}") from exc
        self.pending[s] = True
        self._pending_steps[s] = 0

    def _set_goals(self, slots) -> None:
        self.goal_progress[slots] = self._path_goal[self.path_of[slots]]
        self.has_goal[slots] = self._path_has_goal[self.path_of[slots]]

    def step(self, actions) -> CoreStep:
        if not self.sim.running:
            raise RuntimeError("call reset() before step(): the simulation is not running")
        active = self.alive.copy()
        joining = self.pending.copy()  # egos added since the last step: in SUMO once it inserted them
        n_joining = np.count_nonzero(joining)
        if not (np.count_nonzero(active) or n_joining or np.count_nonzero(self.waiting)):
            raise RuntimeError("every ego is done; call reset() to start a new episode")
        acts, failed, report = self._act(actions, active)
        self.scene_steps += self.scene_running
        table = self.sim.read_table()
        e, n = self.ego, self.n
        prev_progress, prev_speed = e.progress.copy(), e.speed.copy()
        ev = np.zeros((n, len(EVENTS)), bool)
        if n_joining:  # a first reading for them
            self._init[:] = joining
            self._anchor_z[joining] = np.inf
            self._anchor_t[joining] = self.sim.time()
            seen = self._read_egos(table, active | joining, ev)
            present = seen & active
        else:
            present = seen = self._read_egos(table, active, ev)
        if self.dynamic:  # our own geometry decides, not SUMO's lagging reports
            collided = self._free_ego_update(table, present, prev_speed, ev)
        else:
            collided = self._flag(report.collided)
        lost = self._flag(report.teleported) | failed
        time_up = self.scene_running & (self.scene_steps >= self.built.episode_steps)
        delta = np.empty(n)
        reward = np.empty(n, np.float32)
        terminated, truncated = np.empty(n, bool), np.empty(n, bool)
        alive = self.alive  # updated in place: egos that finished leave
        finished = kernels.settle(
            active,
            present,
            collided,
            self._flag(report.arrived),
            lost,
            time_up,
            self.scene,
            self.terminating,
            TRUNCATING,
            self.reward.event_weights,
            self.reward.progress_weight,
            self.reward.speeding_weight,
            self.paths.length,
            self.path_of,
            e.speed,
            e.speed_limit,
            self.dt,
            e.progress,
            prev_progress,
            e.distance_to_goal,
            ev,
            delta,
            reward,
            terminated,
            truncated,
            alive,
        )
        if self.reward.user_terms:
            ctx = StepContext(e, table, ev, delta, active, acts, self.dt)
            reward = self.reward.add_user_terms(ctx, reward)
        joined = None
        if n_joining:
            joined = seen & joining
            self._init[:] = False
            self.pending &= ~joined
            if np.count_nonzero(joined):
                self.controller.reset(e, joined)
                if self.dynamic:
                    e.steering[joined] = self.controller.steer[joined]  # 0, as after reset()
                alive |= joined
            self._check_pending()
        obs = self._observe(table, ev)
        if self.social:  # after the egos' update: a bubble may follow an ego
            self.social.update(table, report)
        if finished:
            done = terminated | truncated
            self.sim.remove_vehicles([self.agent_ids[i] for i in np.flatnonzero(done).tolist()])
        if self.num_envs == 1 and not self.respawn:  # the plain case: the episode ends with its last ego
            if self.scene_running[0] and not (np.count_nonzero(alive) or np.count_nonzero(self.pending)):
                self.scene_running[0], self.scene_over[0] = False, True
            elif not self.scene_running[0] and not self.scene_over[0] and not np.count_nonzero(self.pending):
                self.scene_running[0] = True
        else:
            self._scene_bookkeeping(time_up, finished, terminated, truncated, joined)
        return CoreStep(obs, reward, terminated, truncated, ev, active, alive.copy())

    def _scene_bookkeeping(self, time_up, finished, terminated, truncated, joined) -> None:
        """Scenes whose egos all joined start their clock; with respawn, finished egos are
        replaced and a scene ends at its time limit; without, a scene with no ego left is over."""
        K, N = self.num_envs, self.n_agents
        starting = ~self.scene_running & ~self.scene_over
        if starting.any():
            waiting = (self.pending | self.waiting).reshape(K, N).any(axis=1)
            self.scene_running |= starting & ~waiting
        if self.respawn:
            self.scene_over |= time_up
            if time_up.any():
                self._cancel(time_up)
            if joined is not None:
                self._spawn_failures[joined] = 0
            again = self.waiting.copy()
            if finished:
                again |= terminated | truncated
            again &= ~time_up[self.scene]
            if again.any():
                self._respawn(np.flatnonzero(again))
        else:
            left = (self.alive | self.pending).reshape(K, N).any(axis=1)
            over = self.scene_running & ~left
            self.scene_over |= over
            self.scene_running &= ~over
        self.scene_running &= ~self.scene_over

    def _check_pending(self) -> None:
        """Egos SUMO has not inserted for too long: a respawn tries another start; a scene
        start that cannot place its egos is an error, as at reset()."""
        self._pending_steps[self.pending] += 1
        stuck = self.pending & (self._pending_steps > _INSERT_TRIES)
        if not stuck.any():
            return
        ids = [self.agent_ids[i] for i in np.flatnonzero(stuck).tolist()]
        starting = ~self.scene_running[self.scene] & stuck
        if starting.any():
            raise SimulationError(
                f"SUMO could not insert {ids} in scenario {self.built.name!r} within {_INSERT_TRIES} "
                "steps after a scene reset: their start positions are blocked; check the missions' "
                "start_lane/start_pos"
            )
        self.sim.remove_vehicles(ids)
        self.pending &= ~stuck
        self.waiting |= stuck
        self._spawn_failures[stuck] += 1

    def _cancel(self, scenes: np.ndarray) -> None:
        """Drop the respawns still to come in `scenes` (their episode has ended)."""
        slots = scenes[self.scene] & (self.pending | self.waiting)
        if slots.any():
            self.sim.remove_vehicles([self.agent_ids[i] for i in np.flatnonzero(slots & self.pending).tolist()])
            self.pending &= ~slots
            self.waiting &= ~slots

    def _respawn(self, slots: np.ndarray) -> None:
        """A new ego for each finished slot, on its own mission's start lane (after an
        insertion SUMO could not make, another mission of its scene at random), at a free
        place SUMO picks on that lane (`departPos="random_free"`) and the fastest safe
        speed: SUMO's own insertion checks keep it clear of every vehicle."""
        N = self.n_agents
        for s in slots.tolist():
            k = int(self.scene[s])
            row = s if self._spawn_failures[s] == 0 else int(self._spawn_rng.integers(k * N, (k + 1) * N))
            self.path_of[s] = row
            self._set_goals(np.array([s]))
            self.ego.progress[s] = 0.0
            self.waiting[s] = False
            self._add_ego(s, pos="random_free", speed="max")

    def set_sumo_driven(self, mask) -> None:
        """Hand the egos where `mask` (n,) is True to SUMO's own car-following and lane-change
        models (speed mode 31, lane-change mode 1621, no speed command), driving their route
        to the goal; their actions are ignored from now on, across resets, until handed back
        (False: the env's own modes and controller again). Live egos change at once."""
        mask = np.asarray(mask, bool)
        if mask.shape != (self.n,):
            raise ValueError(
                f"set_sumo_driven: expected a ({self.n},) bool mask (one per ego slot), got shape {mask.shape}"
            )
        changed = mask != self.sumo_driven
        self.sumo_driven = mask.copy()
        if not self.sim.running:
            return
        for i in np.flatnonzero(changed & self.alive).tolist():
            modes = SUMO_DRIVER_MODES if mask[i] else ((0, 0) if self.dynamic else self.config.sumo_modes)
            self.sim.set_modes(self.agent_ids[i], *modes)
        if not self.dynamic:
            self.controller.reset(self.ego)  # no stale speed commands

    def agent_interface(self) -> dict:
        """What a zoo agent needs to know about this env: the fields of `zoo.EnvInterface`."""
        return agent_interface(self.config, self.built, self.config.observations, self.observation_space)

    def social_stats(self) -> dict:
        """Social vehicles this episode, apart from the egos (empty without bubbles or social
        agents): counts of vehicles captured / handed back, driven vehicle-steps, the most
        driven at once, the outcomes of driven vehicles (collision, off_road, reached_goal,
        lost), the vehicles held now ({id: "observed" | "driven"}) and the last step's events
        by vehicle id."""
        return self.social.summary() if self.social else {}

    def render(self, max_size: int = 800, scene: int = 0) -> np.ndarray:
        """An RGB image (H, W, 3) of one scene: the map, its vehicles, egos with their ids."""
        if not self.sim.running:
            raise RuntimeError("call reset() before render(): the simulation is not running")
        if not 0 <= scene < self.num_envs:
            raise ValueError(f"render: scene must be in 0..{self.num_envs - 1}, got {scene!r}")
        if self.raster is None:
            self.raster = self._make_raster()
        table = self.sim.read_table()
        if self.num_envs > 1:  # this scene's vehicles, moved onto the raster of scene 0
            prefix = self.scenes.prefixes[scene]
            keep = np.fromiter((v.startswith(prefix) for v in table.ids), bool, len(table.ids))
            ids = tuple(v for v, k in zip(table.ids, keep, strict=True) if k)
            table = VehicleTable(
                ids,
                {v: i for i, v in enumerate(ids)},
                table.z[keep] - scene * self.scenes.pitch,
                table.u[keep],
                table.heading[keep],
                table.speed[keep],
                table.length[keep],
                table.width[keep],
            )
        N = self.n_agents
        egos = {
            v[len(self.scenes.prefixes[scene]) :]: table.row[v]
            for v in self.agent_ids[scene * N : (scene + 1) * N]
            if v in table.row
        }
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

    def _free_ego_update(
        self, table: VehicleTable, present: np.ndarray, prev_speed: np.ndarray, events: np.ndarray
    ) -> np.ndarray:
        """Collisions (oriented boxes) and off-road (map raster) of egos we move ourselves,
        and the state SUMO does not know; returns the (n,) collision flags."""
        live, e = self._live, self.ego
        collided, off_road = collisions_and_off_road(live, e, table, self.raster)
        events[:, OFF_ROAD] = present & off_road
        moved = live[~self._init[live]]  # not the egos SUMO has just inserted
        e.accel[moved] = (e.speed[moved] - prev_speed[moved]) / self.dt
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
        flags = np.zeros(self.n, bool)
        slot_of = self._slot_of
        for v in vehicle_ids:
            s = slot_of.get(v)
            if s is not None:
                flags[s] = True
        return flags

    def _read_egos(self, table: VehicleTable, active: np.ndarray, events: np.ndarray) -> np.ndarray:
        """Update ego state from SUMO for the `active` slots present in SUMO (a first reading
        where `self._init` is set), flag their geometric events in `events`; returns which of
        them are present."""
        rows = np.fromiter(map(table.row.get, self.agent_ids, repeat(-1)), np.int64, self.n)
        present = active & (rows >= 0)
        e, m, p = self.ego, self.map, self.paths
        if np.count_nonzero(present) == self.n:
            live, ids = self._all_slots, self.agent_ids
            e.row[:] = rows
        else:
            live = np.flatnonzero(present)
            ids = [self.agent_ids[i] for i in live]
            e.row[:] = np.where(present, rows, -1)
        r = self.sim.read_egos(ids, m.lane_row, self._signal_range, self._foes)
        given = self._given
        if self.dynamic and live.size:  # SUMO may remap a free ego's route: project
            given[:] = ~self._init
            moved = live[given[live]]
            if moved.size:
                project_fronts(p, table, rows, moved, self.path_of, e.progress)
        update_state(
            e,
            live,
            rows,
            table,
            r,
            m,
            p,
            self._offsets,
            self._edge_len,
            self.path_of,
            self.goal_progress,
            self.has_goal,
            self._anchor_z,
            self._anchor_t,
            dt=self.dt,
            now=self.sim.time(),
            init=self._init,
            given=given,
            config=self.config,
            events=events,
        )
        self._live = live
        return present

    def _observe(self, table: VehicleTable, events: np.ndarray) -> dict:
        if self._time_left:  # each ego's scene clock
            left = 1.0 - self.scene_steps[self.scene] / self.built.episode_steps
            np.clip(left, 0.0, 1.0, out=self.ego.time_left)
        obs = obs_lib.observe(
            self.config.observations,
            self.config,
            self.ego,
            self._live,
            table,
            events,
            self.paths,
            self.raster,
            self.path_of,
        )
        if self.num_envs > 1 and "ego" in obs:  # x in the scene's own coordinates
            obs["ego"][:, 0] -= self.scene_dx
        return obs
