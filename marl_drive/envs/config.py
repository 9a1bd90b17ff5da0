"""Environment settings: one validated dataclass, so a typo is an error, not a default."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

# the env's vocabulary lives in marl_drive.constants (shared with the zoo); re-exported here
from ..constants import (  # noqa: F401
    ACTION_TYPES,
    DEFAULT_OBSERVATIONS,
    EVENTS,
    IMAGE_KINDS,
    MAX_AGENTS,
    MAX_STEERING,
    MAX_STEERING_RATE,
    OBSERVATION_KINDS,
    VECTOR_KINDS,
)
from .social import Bubble, SocialAgents, check_social, parse_list

MAX_SCENES = 256

# SUMO speed mode / lane-change mode bit fields for each safety level.
# speed mode bits: 1 safe speed, 2 max accel, 4 max decel, 8 right of way, 16 red lights,
# 32 disregard right of way inside junctions. Lane-change mode: 1 the lane changes the
# route requires (strategic), 256/512 "avoid immediate collisions" / "respect gaps" when
# following our commands; 0 = SUMO never changes an ego's lane by itself.
SAFETY_MODES = {
    "on": (31, 513),  # SUMO's own safety checks: egos crash only where SUMO's drivers would
    "relaxed": (39, 257),  # keeps safe following, ignores right of way and red lights
    "off": (38, 0),  # no safe-speed check, no lane change of SUMO's own: egos rear-end, side-swipe
}

DEFAULT_DONE_ON = {
    "collision": True,
    "off_road": True,
    "off_route": False,
    "wrong_way": False,
    "not_moving": False,
    "reached_goal": True,
    # False: the time limit truncates (values bootstrap through it); True: it terminates, so
    # an ego that has not arrived in time has failed and learns that waiting costs
    "reached_max_steps": False,
}

# a crash costs more than an episode's progress on the built-ins (a few hundred metres), so that
# what training learns first is not to collide
# `time_out` is paid on the step an ego reaches the time limit without ending otherwise on it;
# `speeding` per metre above the lane's speed limit (only the free-driving action types can go
# faster), so that a step earns most at the limit
DEFAULT_REWARD_WEIGHTS = {
    "progress": 1.0,
    "speeding": -2.0,
    "collision": -100.0,
    "off_road": -100.0,
    "goal": 20.0,
    "time_out": 0.0,
}

# largest values of SUMO's bit fields: speed mode bits 0-6, lane-change mode bits 0-11
MAX_SPEED_MODE = 127
MAX_LANE_CHANGE_MODE = 4095


def is_int(value: Any) -> bool:
    """An integer of any type (int, numpy integers), but not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """A finite real number of any type (int, float, numpy), but not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


@dataclass
class EnvConfig:
    """Everything about an environment that is not the scenario itself.

    reward_terms: extra reward terms, name -> function(step: StepContext) -> (n_agents,)
    array; each is weighted by `reward_weights[name]` (default 1.0).
    """

    n_agents: int = 1
    # scenes in one SUMO simulation, each a copy of the scenario's network with its own
    # traffic, egos and episode (TorchRL view and SB3 vector env only)
    num_envs: int = 1
    # an ego that terminates is replaced at once by a new one in its scene, whose episode
    # then ends only at its time limit
    respawn: bool = False
    action: str = "lane"
    observations: tuple[str, ...] = DEFAULT_OBSERVATIONS
    seed: int | None = None
    safety: str = "relaxed"  # the egos' safety level, one of `on`, `relaxed`, `off` (SUMO speed and lane-change modes)
    # the safety level of social vehicles under lane actions (those of bubbles and social
    # agents): "on", SUMO's checks, obeys traffic lights and right of way as the background does
    social_safety: str = "on"
    speed_mode: int | None = None  # overrides the safety level's SUMO speed mode
    lane_change_mode: int | None = None  # overrides the safety level's lane-change mode
    lane_change_duration: float = 0.0  # seconds; 0 = instant lane changes
    slow_down_delta: float = 2.0  # m/s below the current speed that slow_down aims for
    neighbors: int = 8  # K nearest vehicles observed
    neighbor_radius: float = 50.0  # metres
    waypoints: int = 12  # L waypoints per lane path
    signal_range: float = 100.0  # metres: the next traffic light is observed (`signals`) within this distance
    junction_foes: int = 4  # conflicts observed by `junction_foes`, nearest first
    junction_range: float = 50.0  # metres ahead on the route within which junction foes are looked for
    waypoint_spacing: float = 3.0  # metres between waypoints
    occupancy_size: int = 64  # cells per side of occupancy_grid and drivable_area
    occupancy_resolution: float = 0.5  # metres per cell
    rgb_size: int = 64  # pixels per side of top_down_rgb
    rgb_resolution: float = 0.5  # metres per pixel
    map_resolution: float = 0.25  # metres per pixel of the static map raster they sample
    wheelbase: float | None = None  # continuous actions: metres; None = 0.6 * ego length
    max_steering: float = MAX_STEERING  # radians of front-wheel angle at steering = +-1
    max_steering_rate: float = MAX_STEERING_RATE  # rad/s, the bound of actuator_dynamic's steering rate
    done_on: Mapping[str, bool] = field(
        default_factory=lambda: dict(DEFAULT_DONE_ON)
    )  # the events that end an ego's episode (terminated)
    not_moving_seconds: float = 60.0  # not_moving: less than not_moving_distance in this time
    not_moving_distance: float = 1.0  # metres, see `not_moving_seconds`
    # weights of the reward terms: built-in `progress`, `speeding`, `collision`, `off_road`, `goal`,
    # `time_out`; `reward_terms`
    reward_weights: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_REWARD_WEIGHTS))
    reward_terms: Mapping[str, Callable] = field(default_factory=dict)
    time_to_teleport: float = -1.0  # SUMO jam teleport delay, seconds; negative disables
    sumo_args: tuple[str, ...] = ()  # extra SUMO options, e.g. ("--lateral-resolution", "0.8")
    # zones where zoo agents take over background vehicles (Bubble or dicts; docs/bubbles.md);
    # make_core checks their zoo names and makes the agents
    bubbles: tuple[Bubble, ...] = ()
    # vehicles zoo agents drive from the start (SocialAgents or dicts {agent, count})
    social_agents: tuple[SocialAgents, ...] = ()

    def __post_init__(self) -> None:
        if not is_int(self.n_agents) or not 1 <= self.n_agents <= MAX_AGENTS:
            raise ValueError(f"n_agents={self.n_agents!r}: must be an integer from 1 to {MAX_AGENTS}")
        self.n_agents = int(self.n_agents)
        if not is_int(self.num_envs) or not 1 <= self.num_envs <= MAX_SCENES:
            raise ValueError(
                f"num_envs={self.num_envs!r}: must be an integer from 1 to {MAX_SCENES} (scenes in one simulation)"
            )
        self.num_envs = int(self.num_envs)
        if self.seed is not None:
            if not is_int(self.seed):
                raise ValueError(f"seed={self.seed!r}: must be an int or None")
            self.seed = int(self.seed)
        if not isinstance(self.respawn, bool):
            raise ValueError(f"respawn={self.respawn!r}: must be True or False")
        if self.action not in ACTION_TYPES:
            raise ValueError(f"action={self.action!r} is not known; valid action types: {list(ACTION_TYPES)}")
        if isinstance(self.observations, str):
            self.observations = (self.observations,)
        self.observations = tuple(self.observations)
        bad = [o for o in self.observations if o not in OBSERVATION_KINDS]
        if bad or not self.observations:
            raise ValueError(
                f"observations={list(self.observations)!r}: unknown kind(s) {bad}; "
                f"choose one or more of {list(OBSERVATION_KINDS)}"
            )
        for name in ("safety", "social_safety"):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in SAFETY_MODES:
                raise ValueError(f"{name}={value!r} is not known; choose one of {list(SAFETY_MODES)}")
        for name, mode, high in (
            ("speed_mode", self.speed_mode, MAX_SPEED_MODE),
            ("lane_change_mode", self.lane_change_mode, MAX_LANE_CHANGE_MODE),
        ):
            if mode is not None:
                if not is_int(mode) or not 0 <= mode <= high:
                    raise ValueError(
                        f"{name}={mode!r}: must be None or a SUMO {name.replace('_', ' ')} "
                        f"bit field, an integer from 0 to {high}"
                    )
                setattr(self, name, int(mode))
        if not isinstance(self.done_on, Mapping):
            raise ValueError(
                f"done_on={self.done_on!r}: must be a dict event -> True/False, e.g. "
                f"{{'collision': True}}; events: {list(DEFAULT_DONE_ON)}"
            )
        unknown = set(self.done_on) - set(DEFAULT_DONE_ON)
        if unknown:
            raise ValueError(
                f"done_on has unknown event(s) {sorted(unknown, key=repr)}; valid: {list(DEFAULT_DONE_ON)}"
            )
        for event, value in self.done_on.items():
            if not isinstance(value, bool):
                raise ValueError(f"done_on[{event!r}]={value!r}: must be True or False")
        self.done_on = {**DEFAULT_DONE_ON, **self.done_on}
        for name in ("not_moving_seconds", "not_moving_distance"):
            value = getattr(self, name)
            if not is_number(value) or not value > 0:
                raise ValueError(f"{name}={value!r}: must be a positive number")
            setattr(self, name, float(value))
        if not isinstance(self.reward_terms, Mapping):
            raise ValueError(f"reward_terms={self.reward_terms!r}: must be a dict name -> function")
        for name, fn in self.reward_terms.items():
            if name in DEFAULT_REWARD_WEIGHTS:
                raise ValueError(f"reward_terms[{name!r}] shadows a built-in term; give it another name")
            if not callable(fn):
                raise ValueError(
                    f"reward_terms[{name!r}]={fn!r} is not callable; give a function "
                    "of the step context returning one value per agent"
                )
        valid_terms = set(DEFAULT_REWARD_WEIGHTS) | set(self.reward_terms)
        if not isinstance(self.reward_weights, Mapping):
            raise ValueError(
                f"reward_weights={self.reward_weights!r}: must be a dict term -> weight, e.g. "
                f"{{'goal': 20.0}}; terms: {sorted(valid_terms)}"
            )
        unknown = set(self.reward_weights) - valid_terms
        if unknown:
            raise ValueError(
                f"reward_weights has unknown term(s) {sorted(unknown, key=repr)}; valid: {sorted(valid_terms)}"
            )
        for name, weight in self.reward_weights.items():
            if not is_number(weight):
                raise ValueError(f"reward_weights[{name!r}]={weight!r}: must be a finite number (int or float)")
        self.reward_weights = {
            **DEFAULT_REWARD_WEIGHTS,
            **{k: 1.0 for k in self.reward_terms},
            **{k: float(w) for k, w in self.reward_weights.items()},
        }
        for name in ("neighbors", "waypoints", "junction_foes", "occupancy_size", "rgb_size"):
            value = getattr(self, name)
            if not is_int(value) or value < 1:
                raise ValueError(f"{name}={value!r}: must be an integer of at least 1")
            setattr(self, name, int(value))
        for name in (
            "waypoint_spacing",
            "neighbor_radius",
            "signal_range",
            "junction_range",
            "occupancy_resolution",
            "rgb_resolution",
            "map_resolution",
            "max_steering",
            "max_steering_rate",
        ):
            value = getattr(self, name)
            if not is_number(value) or not value > 0:
                raise ValueError(f"{name}={value!r}: must be a positive number")
        for name in ("lane_change_duration", "slow_down_delta"):
            value = getattr(self, name)
            if not is_number(value) or value < 0:
                raise ValueError(f"{name}={value!r}: must be a number of at least 0")
        if self.wheelbase is not None and (not is_number(self.wheelbase) or not self.wheelbase > 0):
            raise ValueError(f"wheelbase={self.wheelbase!r}: must be positive metres (or None)")
        if not is_number(self.time_to_teleport):
            raise ValueError(
                f"time_to_teleport={self.time_to_teleport!r}: must be a finite number of seconds "
                "(negative disables SUMO's jam teleports)"
            )
        if isinstance(self.sumo_args, str):
            raise ValueError(
                f"sumo_args={self.sumo_args!r}: must be a list of strings, one per option and "
                f"value, e.g. {self.sumo_args.split()!r}, not one string"
            )
        if not isinstance(self.sumo_args, (list, tuple)) or not all(isinstance(a, str) for a in self.sumo_args):
            raise ValueError(
                f"sumo_args={self.sumo_args!r}: must be a list or tuple of strings, one per option "
                "and value, e.g. ['--begin', '5']"
            )
        self.sumo_args = tuple(self.sumo_args)
        self.bubbles = parse_list(Bubble, self.bubbles, "bubbles")
        self.social_agents = parse_list(SocialAgents, self.social_agents, "social_agents")
        if self.bubbles or self.social_agents:  # the zoo names are checked by make_core (the zoo is above us)
            check_social(self, self.n_agents)
            if self.num_envs > 1:
                raise ValueError(
                    f"num_envs={self.num_envs} with bubbles or social agents is not supported yet; "
                    "use num_envs=1 (several envs in worker processes: collector.num_workers)"
                )
        assert set(DEFAULT_DONE_ON) < set(EVENTS)

    @property
    def n_social(self) -> int:
        """Vehicles placed for social agents at the start of each episode."""
        return sum(s.count for s in self.social_agents)

    @property
    def social_modes(self) -> tuple[int, int]:
        """SUMO speed and lane-change modes of the social vehicles a zoo agent drives (lane actions)."""
        return SAFETY_MODES[self.social_safety]

    @property
    def sumo_modes(self) -> tuple[int, int]:
        speed, lane_change = SAFETY_MODES[self.safety]
        return (
            self.speed_mode if self.speed_mode is not None else speed,
            self.lane_change_mode if self.lane_change_mode is not None else lane_change,
        )


ENV_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig))


def split_overrides(
    overrides: Mapping[str, Any], scenario_params: Mapping[str, Any], scenario: str
) -> tuple[dict, dict]:
    """Split user overrides into env settings and scenario parameters; unknown names raise."""
    env, scen = {}, {}
    for key, value in overrides.items():
        if key in ENV_FIELDS:
            env[key] = value
        elif key in scenario_params:
            scen[key] = value
        else:
            raise ValueError(
                f"unknown setting {key!r} for scenario {scenario!r}. Environment settings: "
                f"{sorted(ENV_FIELDS)}; scenario parameters: {sorted(scenario_params)}"
            )
    return env, scen
