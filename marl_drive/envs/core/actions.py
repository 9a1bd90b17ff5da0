"""Action types: their spaces, validation and how they reach SUMO.

`lane` (Discrete(4)): SUMO drives along the lane. keep_lane and the lane changes aim for
the lane's speed limit, slow_down aims `slow_down_delta` m/s below the current speed; the
ego's SUMO speed mode decides whether car-following safety still caps that speed. Speed
commands are sent only when the target changes, so steady driving costs no SUMO calls.
"""
from __future__ import annotations

import numpy as np
from gymnasium import spaces as gs

from .sim import TraCIException

from .kernels import CHANGE_LEFT, CHANGE_RIGHT, SLOW_DOWN, lane_commands

LANE_ACTIONS = ("keep_lane", "slow_down", "change_lane_left", "change_lane_right")
KEEP_LANE = 0
assert (SLOW_DOWN, CHANGE_LEFT, CHANGE_RIGHT) == (1, 2, 3)


def action_space(action: str) -> gs.Space:
    if action == "lane":
        return gs.Discrete(len(LANE_ACTIONS))
    raise ValueError(f"unknown action type {action!r}")


def check_lane_actions(actions: np.ndarray, active: np.ndarray, agent_names) -> np.ndarray:
    """Validate (n,) lane actions of the active egos; returns them as int64.

    Raises ValueError naming the agent, the value and the space.
    """
    a = np.asarray(actions)
    if a.shape != active.shape:
        raise ValueError(f"expected {active.shape[0]} lane actions (one per agent slot), got shape {a.shape}")
    if a.dtype.kind in "iu":
        ok = (a >= 0) & (a < len(LANE_ACTIONS))
        if ok.all():
            return a  # the common case: valid integers
    elif a.dtype.kind == "f":
        ok = np.isfinite(a) & (a == np.round(a))
    else:
        bad = int(np.flatnonzero(active)[0]) if active.any() else 0
        raise ValueError(f"action {a[bad]!r} for agent {agent_names[bad]!r} is not in Discrete(4) "
                         f"(one of {LANE_ACTIONS} as 0..3)")
    ok &= (a >= 0) & (a < len(LANE_ACTIONS))
    bad = np.flatnonzero(active & ~ok)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"action {a[i]!r} for agent {agent_names[i]!r} is not in Discrete(4) "
                         f"(integers 0..3: {', '.join(f'{k}={n}' for k, n in enumerate(LANE_ACTIONS))})")
    return np.where(active, a, KEEP_LANE).astype(np.int64)


class LaneController:
    """Turns lane actions into SUMO speed and lane-change commands."""

    def __init__(self, sim, ego_ids, slow_down_delta: float, lane_change_duration: float):
        self.sim = sim
        self.ids = list(ego_ids)
        self.delta = slow_down_delta
        self.duration = lane_change_duration
        self.commanded = np.full(len(self.ids), np.nan)

    def reset(self) -> None:
        self.commanded[:] = np.nan

    def apply(self, actions: np.ndarray, active: np.ndarray, speed: np.ndarray,
              speed_limit: np.ndarray) -> np.ndarray:
        """Send the commands; returns (n,) bool of egos SUMO refused a command for."""
        failed = np.zeros(len(self.ids), bool)
        slots, targets, changers, directions = lane_commands(actions, active, speed, speed_limit,
                                                             self.delta, self.commanded)
        for i, target in zip(slots.tolist(), targets.tolist()):
            try:
                self.sim.set_speed(self.ids[i], target)
            except TraCIException:
                failed[i] = True
        for i, direction in zip(changers.tolist(), directions.tolist()):
            try:
                self.sim.change_lane(self.ids[i], direction, self.duration)
            except TraCIException:
                failed[i] = True
        return failed
