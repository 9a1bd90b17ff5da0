"""The zoo agent contract: what an agent knows about its env and how it is called.

A zoo agent drives a *batch* of vehicles with one call, so a bubble can hand all the
vehicles it took over to one agent:

    agent.act(obs) -> actions    obs: the core's observation dict, kind -> (k, ...) arrays
                                 (nested dicts for neighbors / waypoints, as the core builds them)
                                 actions: (k,) int64 (lane) or (k, 3) float32 (continuous,
                                 actuator_dynamic)
    agent.reset(seed=None)       a new episode; a seed reseeds whatever the agent draws

Attributes: `name` ("keep_lane-v0"), `action` (the action type it emits here), `actions`
(every type it can emit), `observations` (the kinds `act` reads for `action`) and
`sumo_driven` (True: leave the vehicle to SUMO's own models instead of applying actions).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from ..constants import MAX_STEERING, MAX_STEERING_RATE


@dataclass(frozen=True)
class EnvInterface:
    """What an agent may need to know about the env it drives in.

    The defaults are `EnvConfig`'s (0.1 s steps, a 5 m ego: 3 m wheelbase). `observations`
    and `observation_space` describe what the env provides; None means unknown (not checked
    when the agent is made).
    """

    dt: float = 0.1  # seconds per env step (step_length * action_repeat)
    wheelbase: float = 3.0  # metres, of the bicycle model
    max_steering: float = MAX_STEERING  # radians of front-wheel angle at steering = +-1
    max_steering_rate: float = MAX_STEERING_RATE  # rad/s, the actuator_dynamic bound
    observations: tuple[str, ...] | None = None  # the kinds the env provides
    observation_space: object | None = None  # gymnasium Dict space of one vehicle's observation


INTERFACE_FIELDS = tuple(f.name for f in fields(EnvInterface))


def core_of(env):
    """The `DrivingCore` behind a marl_drive env (PettingZoo, Gymnasium, TorchRL view or the core)."""
    for candidate in (env, getattr(env, "unwrapped", None)):
        core = getattr(candidate, "core", None)
        if core is not None and hasattr(core, "config"):
            return core
    if hasattr(env, "config") and hasattr(env, "controller"):
        return env
    raise ValueError(
        f"env={env!r} is not a marl_drive environment; give one made by marl_drive.make_env, "
        "gymnasium.make('marl_drive/Driving-v0'), marl_drive.make_torchrl_env, or its core"
    )


def interface_of(env, **overrides) -> tuple[str, EnvInterface]:
    """(the env's action type, its interface); `overrides` replace single fields."""
    core = core_of(env)
    return core.config.action, make_interface(EnvInterface(**core.agent_interface()), overrides)


def make_interface(base: EnvInterface | None = None, overrides: Mapping | None = None) -> EnvInterface:
    base = base or EnvInterface()
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(INTERFACE_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown agent interface setting(s) {unknown}; valid: {list(INTERFACE_FIELDS)} "
            "(or env= a marl_drive env to read them from)"
        )
    if overrides.get("observations") is not None:
        kinds = overrides["observations"]
        overrides["observations"] = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    for name in ("dt", "wheelbase", "max_steering", "max_steering_rate"):
        value = overrides.get(name, getattr(base, name))
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
            raise ValueError(f"agent interface {name}={value!r}: must be a positive number")
    return replace(base, **overrides)


class ZooAgent:
    """Base class of the built-in agents (a user agent only needs `act`; see the module doc)."""

    name: str = "?"
    action: str = "?"
    actions: tuple[str, ...] = ()
    observations: tuple[str, ...] = ()
    sumo_driven: bool = False

    def __init__(self, action: str, interface: EnvInterface):
        self.action, self.interface = action, interface

    def reset(self, seed: int | None = None) -> None:
        """A new episode; a deterministic agent has nothing to forget."""

    def act(self, obs: Mapping) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<zoo agent {self.name} ({self.action})>"


def batch_size(obs: Mapping) -> int:
    """k, the leading axis shared by every observation array in `obs`."""
    for value in obs.values():
        return batch_size(value) if isinstance(value, Mapping) else len(value)
    raise ValueError("empty observation dict: give kind -> (k, ...) arrays (at least one kind)")


def stack_observations(per_vehicle: Sequence[Mapping]) -> dict:
    """Per-vehicle observation dicts -> one batch dict, kind -> (k, ...) arrays (nested dicts kept)."""
    first = per_vehicle[0]
    return {
        key: stack_observations([o[key] for o in per_vehicle])
        if isinstance(first[key], Mapping)
        else np.stack([o[key] for o in per_vehicle])
        for key in first
    }
