"""Baseline policies for every action type: `random` and a scripted `keep_lane`.

A policy is a callable `policy(obs: dict[agent, observation]) -> dict[agent, action]`,
so it drives a PettingZoo env directly. `keep_lane` with continuous or steering-rate
actions follows the current lane's waypoints (pure pursuit) at 80 % of the speed limit; it
needs the `ego` and `waypoints` observations.
"""
from __future__ import annotations

import numpy as np

from .envs.core import EGO_FIELDS
from .envs.core.actions import LANE_ACTIONS

POLICIES = ("random", "keep_lane")
_E = {name: i for i, name in enumerate(EGO_FIELDS)}


def make_policy(name: str, env, seed: int | None = None):
    """A baseline policy for the PettingZoo `env` (its action type decides the actions)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {list(POLICIES)}")
    core = env.core
    action = core.config.action
    if name == "random":
        rng = np.random.default_rng(seed)
        space = core.action_space
        if action == "lane":
            return lambda obs: {a: int(rng.integers(space.n)) for a in obs}
        return lambda obs: {a: rng.uniform(space.low, space.high).astype(np.float32) for a in obs}
    if action == "lane":
        keep = LANE_ACTIONS.index("keep_lane")
        return lambda obs: {a: keep for a in obs}
    missing = {"ego", "waypoints"} - set(core.config.observations)
    if missing:
        raise ValueError(f"the keep_lane policy for {action!r} actions steers by the observations "
                         f"'ego' and 'waypoints'; add {sorted(missing)} to observations=")
    c = core.config
    wheelbase = core.controller.wheelbase[0]
    dt = core.dt

    def keep_lane(obs):
        out = {}
        for agent, o in obs.items():
            ego = o["ego"]
            wp, mask = o["waypoints"]["features"][1], o["waypoints"]["mask"][1]  # current lane
            speed = ego[_E["speed"]]
            ahead = np.flatnonzero(mask & (wp[:, 0] > 1.0))
            steer, limit = 0.0, ego[_E["speed_limit"]]
            if ahead.size:
                dist = np.hypot(wp[ahead, 0], wp[ahead, 1])
                x, y = wp[ahead[np.argmin(np.abs(dist - max(4.0, 0.8 * speed)))], :2]
                steer = np.arctan(2.0 * wheelbase * y / (x * x + y * y))  # pure pursuit
                limit = min(limit, wp[ahead, 4].min())  # slow down before slower lanes ahead
            target = 0.8 * limit
            gap = target - speed
            throttle, brake = float(np.clip(0.5 * gap, 0, 1)), float(np.clip(-0.5 * gap, 0, 1))
            if action == "continuous":
                third = np.clip(steer / c.max_steering, -1.0, 1.0)
            else:
                third = np.clip((steer - ego[_E["steering"]]) / dt, -c.max_steering_rate, c.max_steering_rate)
            out[agent] = np.array([throttle, brake, third], np.float32)
        return out

    return keep_lane
