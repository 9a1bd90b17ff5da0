"""Environment views over the driving core: PettingZoo (multi-agent) and Gymnasium (one ego)."""
from .config import ACTION_TYPES, OBSERVATION_KINDS, EnvConfig
from .core import EVENTS, LANE_ACTIONS, SimulationError, StepContext
from .factory import make_core
from .gym_env import DrivingEnv
from .parallel_env import DrivingParallelEnv

__all__ = ["ACTION_TYPES", "DrivingEnv", "DrivingParallelEnv", "EVENTS", "EnvConfig", "LANE_ACTIONS",
           "OBSERVATION_KINDS", "SimulationError", "StepContext", "make_core"]
