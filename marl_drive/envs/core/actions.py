"""Action types: their spaces, validation and how they reach SUMO.

`lane` (Discrete(4)): SUMO drives along the lane. keep_lane and the lane changes aim for
the lane's speed limit, slow_down aims `slow_down_delta` m/s below the current speed; the
ego's SUMO speed mode decides whether car-following safety still caps that speed. Speed
commands are sent only when the target changes, so steady driving costs no SUMO calls.

`continuous` (Box: throttle 0..1, brake 0..1, steering -1..1) and `actuator_dynamic`
(the same with a steering rate in rad/s): a kinematic bicycle model integrated here moves
the ego, which is placed in SUMO each step (moveToXY), so background traffic sees it. It
can leave its lane and the road.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces as gs

# names and spaces live in marl_drive.constants (the zoo reads them there); re-exported here
from ...constants import CONTINUOUS_FIELDS, DYNAMIC_ACTIONS, KEEP_LANE, LANE_ACTIONS, action_space  # noqa: F401
from ...scenarios.params import DEFAULT_EGO_TYPE
from .kernels import bicycle_step, lane_actions_valid, lane_commands
from .sim import TraCIException

DEFAULT_MAX_SPEED = 55.55  # m/s, SUMO's default maxSpeed of a passenger car (not in DEFAULT_EGO_TYPE)
SUMO_DRIVER_MODES = (31, 1621)  # vehicles SUMO drives: speed mode every safety check; lane changes SUMO's default


def ego_vtype(built) -> dict:
    """The SUMO vType attributes of the egos of a built scenario, over `DEFAULT_EGO_TYPE`."""
    return {**DEFAULT_EGO_TYPE, **dict(built.params.get("ego_type", {}))}


def wheelbase_of(config, built) -> float:
    """Metres between the axles of the bicycle model: `config.wheelbase`, else 0.6 of the ego's length
    (the value continuous actions use; zoo agents get it under lane actions too)."""
    return float(config.wheelbase or 0.6 * float(ego_vtype(built)["length"]))


def agent_interface(config, built, observations, observation_space) -> dict:
    """What a zoo agent needs to know about an env with `config` on `built` (the fields of
    `zoo.EnvInterface`): seconds per env step, the bicycle model's wheelbase and steering
    limits, and the observation kinds served with their space."""
    return {
        "dt": float(built.step_length * built.action_repeat),
        "wheelbase": wheelbase_of(config, built),
        "max_steering": float(config.max_steering),
        "max_steering_rate": float(config.max_steering_rate),
        "observations": tuple(observations),
        "observation_space": observation_space,
    }


def check_box_actions(actions, active: np.ndarray, agent_names, space: gs.Space) -> np.ndarray:
    """Validate (n, 3) continuous actions of the active egos; returns them as float64.

    Raises ValueError naming the agent, the value and the space.
    """
    if not isinstance(space, gs.Box):
        raise TypeError(f"continuous actions are checked against a Box space, got {space}")
    a = np.asarray(actions)
    if a.shape != active.shape + space.shape or a.dtype.kind not in "iuf":
        raise ValueError(
            f"expected an array of shape {active.shape + space.shape} (one {space} action "
            f"per agent slot), got {a.dtype} {a.shape}"
        )
    a = a.astype(np.float64)
    ok = np.isfinite(a).all(axis=1) & (a >= space.low).all(axis=1) & (a <= space.high).all(axis=1)
    bad = np.flatnonzero(active & ~ok)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"action {a[i].tolist()} for agent {agent_names[i]!r} is not in {space} "
            f"({', '.join(CONTINUOUS_FIELDS)} within low={space.low.tolist()} "
            f"high={space.high.tolist()}, no NaN)"
        )
    return a


def check_lane_actions(actions: np.ndarray, active: np.ndarray, agent_names) -> np.ndarray:
    """Validate (n,) lane actions of the active egos; returns them as int64.

    Raises ValueError naming the agent, the value and the space.
    """
    a = np.asarray(actions)
    if a.shape != active.shape:
        raise ValueError(f"expected {active.shape[0]} lane actions (one per agent slot), got shape {a.shape}")
    if a.dtype.kind in "iu":
        if lane_actions_valid(a, len(LANE_ACTIONS)):
            return a  # the common case: valid integers
        ok = np.ones(a.shape, bool)
    elif a.dtype.kind == "f":
        ok = np.isfinite(a) & (a == np.round(a))
    else:
        first = int(np.flatnonzero(active)[0]) if active.any() else 0
        raise ValueError(
            f"action {a[first]!r} for agent {agent_names[first]!r} is not in Discrete(4) "
            f"(one of {LANE_ACTIONS} as 0..3)"
        )
    ok &= (a >= 0) & (a < len(LANE_ACTIONS))
    bad = np.flatnonzero(active & ~ok)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"action {a[i]!r} for agent {agent_names[i]!r} is not in Discrete(4) "
            f"(integers 0..3: {', '.join(f'{k}={n}' for k, n in enumerate(LANE_ACTIONS))})"
        )
    return np.where(active, a, KEEP_LANE).astype(np.int64)


class LaneController:
    """Turns lane actions into SUMO speed and lane-change commands."""

    def __init__(self, sim, ego_ids, slow_down_delta: float, lane_change_duration: float):
        self.sim = sim
        self.ids = list(ego_ids)
        self.delta = slow_down_delta
        self.duration = lane_change_duration
        self.commanded = np.full(len(self.ids), np.nan)

    def reset(self, ego, slots=None) -> None:
        """Forget the speed commands sent (of `slots`, a bool mask or indices; default all)."""
        self.commanded[slice(None) if slots is None else slots] = np.nan

    def apply(self, actions: np.ndarray, active: np.ndarray, speed: np.ndarray, speed_limit: np.ndarray) -> np.ndarray:
        """Send the commands; returns (n,) bool of egos SUMO refused a command for."""
        failed = np.zeros(len(self.ids), bool)
        slots, targets, changers, directions = lane_commands(
            actions, active, speed, speed_limit, self.delta, self.commanded
        )
        refused = self.sim.lane_commands(
            self.ids, slots.tolist(), targets.tolist(), changers.tolist(), directions.tolist(), self.duration
        )
        if refused:
            failed[refused] = True
        return failed


class DynamicsController:
    """Moves egos by the kinematic bicycle model and places them in SUMO (moveToXY).

    The ego state (centre, heading, speed, steering angle) lives here; SUMO only mirrors
    it, so its reported position equals ours after each step.
    """

    def __init__(
        self,
        sim,
        ego_ids,
        *,
        steering_is_rate: bool,
        wheelbase,
        max_steering,
        max_steering_rate,
        accel,
        decel,
        max_speed,
        length,
        step_length,
    ):
        n = len(ego_ids)
        self.sim, self.ids, self.rate = sim, list(ego_ids), steering_is_rate
        full = lambda v: np.broadcast_to(np.asarray(v, float), (n,)).copy()  # noqa: E731
        self.wheelbase, self.max_steer = full(wheelbase), full(max_steering)
        self.max_rate, self.accel, self.decel = full(max_steering_rate), full(accel), full(decel)
        self.max_speed, self.half_length = full(max_speed), 0.5 * full(length)
        self.dt = step_length
        self.z = np.zeros(n, complex)
        self.heading = np.zeros(n)
        self.speed = np.zeros(n)
        self.steer = np.zeros(n)

    def reset(self, ego, slots=None) -> None:
        """Start from where SUMO inserted the egos (of `slots`, a bool mask or indices; default all)."""
        s = slice(None) if slots is None else slots
        self.z[s], self.heading[s], self.speed[s] = ego.z[s], ego.heading[s], ego.speed[s]
        self.steer[s] = 0.0

    def sync(self, slots: np.ndarray, z: np.ndarray, heading: np.ndarray, speed: np.ndarray) -> None:
        """Take the state of the egos in `slots` (n,) bool from SUMO (egos SUMO drives)."""
        self.z[slots], self.heading[slots], self.speed[slots] = z[slots], heading[slots], speed[slots]
        self.steer[slots] = 0.0

    def apply(self, actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Integrate one SUMO step and place the egos; returns (n,) bool of refused commands."""
        bicycle_step(
            active,
            actions[:, 0],
            actions[:, 1],
            actions[:, 2],
            self.rate,
            self.z,
            self.heading,
            self.speed,
            self.steer,
            self.wheelbase,
            self.max_steer,
            self.max_rate,
            self.accel,
            self.decel,
            self.max_speed,
            self.dt,
        )
        front = self.z + self.half_length * np.exp(1j * self.heading)  # SUMO places the front bumper
        angle = 90.0 - np.degrees(self.heading)
        failed = np.zeros(len(self.ids), bool)
        for i in np.flatnonzero(active).tolist():
            try:
                self.sim.place(self.ids[i], front[i].real, front[i].imag, angle[i], self.speed[i])
            except TraCIException:
                failed[i] = True
        return failed


def make_controller(sim, ids, config, built, dt: float):
    """The controller of `config.action` for the vehicles `ids` (egos or social vehicles):
    a DynamicsController sized from the scenario's ego vType, or a LaneController."""
    if config.action in DYNAMIC_ACTIONS:
        ego_type = ego_vtype(built)
        return DynamicsController(
            sim,
            ids,
            steering_is_rate=config.action == "actuator_dynamic",
            wheelbase=wheelbase_of(config, built),
            max_steering=config.max_steering,
            max_steering_rate=config.max_steering_rate,
            accel=float(ego_type["accel"]),
            decel=float(ego_type["decel"]),
            max_speed=float(ego_type.get("maxSpeed", DEFAULT_MAX_SPEED)),
            length=float(ego_type["length"]),
            step_length=built.step_length,
        )
    return LaneController(sim, ids, config.slow_down_delta, max(config.lane_change_duration, dt))
