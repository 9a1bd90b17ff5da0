"""The array core: one SUMO simulation, N egos, (n_agents, ...) arrays in and out."""

from .actions import LANE_ACTIONS
from .core import CoreStep, DrivingCore
from .events import EVENTS
from .observations import (
    EGO_FIELDS,
    JUNCTION_FOE_FIELDS,
    NEIGHBOR_FIELDS,
    SIGNAL_FIELDS,
    WAYPOINT_FIELDS,
    WAYPOINT_LANES,
)
from .rewards import StepContext
from .sim import SimulationError

__all__ = [
    "CoreStep",
    "DrivingCore",
    "EVENTS",
    "EGO_FIELDS",
    "JUNCTION_FOE_FIELDS",
    "LANE_ACTIONS",
    "NEIGHBOR_FIELDS",
    "SIGNAL_FIELDS",
    "SimulationError",
    "StepContext",
    "WAYPOINT_FIELDS",
    "WAYPOINT_LANES",
]
