"""The env's vocabulary, shared by the env and the zoo: action types, observation kinds and
their layouts, event names, limits. A leaf: it imports nothing of marl_drive, so the zoo
can speak the env's language without importing the env (and the env never imports the zoo).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces as gs

# -- actions -----------------------------------------------------------------------------
ACTION_TYPES = ("lane", "continuous", "actuator_dynamic")
DYNAMIC_ACTIONS = ("continuous", "actuator_dynamic")  # moved by the bicycle model (moveToXY)
LANE_ACTIONS = ("keep_lane", "slow_down", "change_lane_left", "change_lane_right")
KEEP_LANE, SLOW_DOWN, CHANGE_LEFT, CHANGE_RIGHT = range(len(LANE_ACTIONS))  # lane action codes
CONTINUOUS_FIELDS = ("throttle", "brake", "steering")
MAX_STEERING = 0.6  # default radians of front-wheel angle at steering = +-1
MAX_STEERING_RATE = 1.0  # default rad/s, the bound of actuator_dynamic's steering rate


def action_space(action: str, max_steering_rate: float = MAX_STEERING_RATE) -> gs.Space:
    """The gymnasium space of one vehicle's action of type `action`."""
    if action == "lane":
        return gs.Discrete(len(LANE_ACTIONS))
    if action == "continuous":
        return gs.Box(np.array([0, 0, -1], np.float32), np.array([1, 1, 1], np.float32), dtype=np.float32)
    if action == "actuator_dynamic":
        r = np.float32(max_steering_rate)
        return gs.Box(np.array([0, 0, -r], np.float32), np.array([1, 1, r], np.float32), dtype=np.float32)
    raise ValueError(f"unknown action type {action!r}")


# -- observations ------------------------------------------------------------------------
VECTOR_KINDS = ("ego", "neighbors", "waypoints", "events", "signals", "junction_foes", "time_left")
IMAGE_KINDS = ("occupancy_grid", "drivable_area", "top_down_rgb")  # drawn from the map raster
OBSERVATION_KINDS = VECTOR_KINDS + IMAGE_KINDS  # every valid kind
# signals is opt-in: on intersection it made DQN learn worse at 40k and 100k frames (one seed each)
DEFAULT_OBSERVATIONS = ("ego", "neighbors", "waypoints", "events")

EGO_FIELDS = (
    "x",
    "y",
    "heading",
    "speed",
    "acceleration",
    "yaw_rate",
    "lane_index",
    "lateral_offset",
    "speed_limit",
    "route_progress",
    "distance_to_goal",
    "steering",
)
NEIGHBOR_FIELDS = ("rel_x", "rel_y", "rel_heading", "speed", "length", "width")
WAYPOINT_FIELDS = ("rel_x", "rel_y", "rel_heading", "lane_width", "speed_limit")
WAYPOINT_LANES = ("left", "current", "right")  # lane offsets +1, 0, -1
# the next traffic light on the ego's route (within EnvConfig.signal_range, else all zero):
# present 1, distance in metres to its stop line, and its state for the ego's lane as one-hot
# red (SUMO's r, R, u, s: stop), yellow (y, Y) or green (g, G); a light that is off is present
# with no colour
SIGNAL_FIELDS = ("present", "distance", "red", "yellow", "green")
# the vehicles whose path through a junction crosses or merges with the ego's (SUMO's
# vehicle.getJunctionFoes, and the vehicles already on crossing internal lanes), nearest
# conflict first: metres each of the two still has to drive to the conflict point (negative
# once inside it) and out of it, the foe's speed, and who has to yield (SUMO's right of way:
# 1 = must yield; both 1 on links of equal rank; the ego yields to a foe already inside)
JUNCTION_FOE_FIELDS = (
    "ego_distance",
    "foe_distance",
    "ego_exit_distance",
    "foe_exit_distance",
    "foe_speed",
    "ego_yields",
    "foe_yields",
)
SIGNAL_COLOURS = {"r": 2, "R": 2, "u": 2, "s": 2, "y": 3, "Y": 3, "g": 4, "G": 4}  # state char -> field

# -- events ------------------------------------------------------------------------------
EVENTS = (
    "collision",
    "off_road",
    "off_route",
    "wrong_way",
    "not_moving",
    "reached_goal",
    "reached_max_steps",
    "lost",
)

# -- limits ------------------------------------------------------------------------------
MAX_AGENTS = 32  # egos in one scene
MAX_SOCIAL = 1024  # social slots in one env (bubble capacities plus placed social vehicles)
