"""The built-in zoo agents: random-v0, keep_lane-v0, sumo-v0. Each `act` is one vectorised
pass over the batch of vehicles."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from gymnasium import spaces as gs

from ..constants import ACTION_TYPES, EGO_FIELDS, KEEP_LANE, WAYPOINT_FIELDS, WAYPOINT_LANES, action_space
from .agent import EnvInterface, ZooAgent, batch_size
from .registry import register

_E = {name: i for i, name in enumerate(EGO_FIELDS)}
_W = {name: i for i, name in enumerate(WAYPOINT_FIELDS)}
_CURRENT = WAYPOINT_LANES.index("current")
# lane actions need nothing (SUMO follows the lane); steering needs the ego state and the lane ahead
_FOLLOW_OBS = {"lane": (), "continuous": ("ego", "waypoints"), "actuator_dynamic": ("ego", "waypoints")}


@register(
    "random-v0",
    actions=ACTION_TYPES,
    observations=(),
    description="uniform random actions from the action space, seeded by reset(seed)",
)
class RandomAgent(ZooAgent):
    def __init__(self, action: str, interface: EnvInterface):
        super().__init__(action, interface)
        self.space = action_space(action, interface.max_steering_rate)
        self.rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs: Mapping) -> np.ndarray:
        k = batch_size(obs)
        if isinstance(self.space, gs.Discrete):  # lane actions
            return self.rng.integers(int(self.space.n), size=k)
        assert isinstance(self.space, gs.Box)
        low, high = self.space.low.astype(np.float64), self.space.high.astype(np.float64)
        return self.rng.uniform(low, high, size=(k, len(low))).astype(np.float32)


@register(
    "keep_lane-v0",
    actions=ACTION_TYPES,
    observations=_FOLLOW_OBS,
    description="lane: keep_lane; continuous / actuator_dynamic: pure pursuit on the current "
    "lane's waypoints at 80% of the lowest speed limit ahead, slower before bends",
)
class KeepLaneAgent(ZooAgent):
    lookahead_min = 4.0  # metres; the pursuit point is max(lookahead_min, lookahead_time * speed) ahead
    lookahead_time = 0.8  # seconds
    speed_fraction = 0.8  # of the lowest speed limit ahead
    gain = 0.5  # throttle / brake per m/s of speed error
    # bends ahead: at most this lateral acceleration in them, reached braking at most this hard
    # (a pursuit point far ahead cuts a tight turn: slower, it is nearer and the car keeps to the lane)
    lateral_accel = 2.5  # m/s^2
    bend_decel = 2.0  # m/s^2

    def act(self, obs: Mapping) -> np.ndarray:
        if self.action == "lane":
            return np.full(batch_size(obs), KEEP_LANE, np.int64)
        return self._pursue(obs)

    def _pursue(self, obs: Mapping) -> np.ndarray:
        ego = np.asarray(obs["ego"], np.float64)  # (k, E)
        waypoints = obs["waypoints"]
        wp = np.asarray(waypoints["features"][:, _CURRENT], np.float64)  # (k, L, 5) on the current lane
        x, y = wp[..., _W["rel_x"]], wp[..., _W["rel_y"]]  # (k, L) in the ego frame
        speed = ego[:, _E["speed"]]
        ahead = np.asarray(waypoints["mask"][:, _CURRENT], bool) & (x > 1.0)  # (k, L)
        has_target = ahead.any(axis=1)
        # the waypoint ahead nearest to the lookahead distance
        lookahead = np.maximum(self.lookahead_min, self.lookahead_time * speed)
        miss = np.where(ahead, np.abs(np.hypot(x, y) - lookahead[:, None]), np.inf)
        rows = np.arange(len(ego))
        pick = miss.argmin(axis=1)
        tx, ty = x[rows, pick], y[rows, pick]
        r2 = np.where(has_target, tx * tx + ty * ty, 1.0)
        steer = np.where(has_target, np.arctan(2.0 * self.interface.wheelbase * ty / r2), 0.0)  # pure pursuit
        # slow down before slower lanes ahead, and before bends
        limit = np.minimum(ego[:, _E["speed_limit"]], np.where(ahead, wp[..., _W["speed_limit"]], np.inf).min(axis=1))
        gap = np.minimum(self.speed_fraction * limit, self._bend_speed(wp, waypoints["mask"][:, _CURRENT])) - speed
        out = np.empty((len(ego), 3), np.float32)
        out[:, 0] = np.clip(self.gain * gap, 0.0, 1.0)  # throttle
        out[:, 1] = np.clip(-self.gain * gap, 0.0, 1.0)  # brake
        i = self.interface
        if self.action == "continuous":
            out[:, 2] = np.clip(steer / i.max_steering, -1.0, 1.0)
        else:  # steering rate towards the pursuit angle within one step
            out[:, 2] = np.clip((steer - ego[:, _E["steering"]]) / i.dt, -i.max_steering_rate, i.max_steering_rate)
        return out

    def _bend_speed(self, wp: np.ndarray, mask) -> np.ndarray:
        """(k,) the highest speed now from which each vehicle can slow (at `bend_decel`) to
        the speed of every bend among its waypoints (`lateral_accel` over their curvature)."""
        valid = np.asarray(mask, bool)  # (k, L)
        x, y, h = wp[..., _W["rel_x"]], wp[..., _W["rel_y"]], wp[..., _W["rel_heading"]]
        turn = np.abs(np.angle(np.exp(1j * (h[:, 1:] - h[:, :-1]))))  # (k, L-1) heading change per segment
        step = np.maximum(np.hypot(x[:, 1:] - x[:, :-1], y[:, 1:] - y[:, :-1]), 1e-3)
        pair = valid[:, 1:] & valid[:, :-1]
        curvature = np.where(pair, turn / step, 0.0)
        bend = np.sqrt(self.lateral_accel / np.maximum(curvature, 1e-6))
        ahead = np.maximum(np.hypot(x[:, :-1], y[:, :-1]) * np.sign(x[:, :-1]), 0.0)  # metres to the bend
        return np.sqrt(bend**2 + 2.0 * self.bend_decel * ahead).min(axis=1, initial=np.inf)


@register(
    "sumo-v0",
    actions=ACTION_TYPES,
    observations=_FOLLOW_OBS,
    description="left to SUMO's own driver models (sumo_driven); act() gives keep_lane, "
    "and keep_lane-v0's lane following where steering must be given",
)
class SumoAgent(KeepLaneAgent):
    """A vehicle SUMO keeps driving. A bubble that meets `sumo_driven` leaves the vehicle to
    SUMO and never applies actions; where something must be applied (an ego under lane
    actions) keep_lane hands speed and lane keeping to SUMO."""

    sumo_driven = True
