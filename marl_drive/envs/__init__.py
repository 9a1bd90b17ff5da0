"""Environment views over the driving core: PettingZoo (multi-agent), Gymnasium (one ego) and
TorchRL (`DrivingTorchEnv`, `make_torchrl_env`; imported on first use, torchrl is heavy), and
`from_pettingzoo`: any PettingZoo ParallelEnv as a TorchRL env for marl_drive's trainers."""

from .config import ACTION_TYPES, DEFAULT_OBSERVATIONS, OBSERVATION_KINDS, EnvConfig
from .core import EVENTS, LANE_ACTIONS, SimulationError, StepContext
from .factory import make_core
from .gym_env import DrivingEnv
from .parallel_env import DrivingParallelEnv

__all__ = [
    "ACTION_TYPES",
    "DrivingEnv",
    "DrivingParallelEnv",
    "EVENTS",
    "EnvConfig",
    "LANE_ACTIONS",
    "DrivingTorchEnv",
    "make_torchrl_env",
    "from_pettingzoo",
    "PettingZooTorchEnv",
    "DEFAULT_OBSERVATIONS",
    "OBSERVATION_KINDS",
    "SimulationError",
    "StepContext",
    "make_core",
]


def __getattr__(name):  # the TorchRL view loads torch and torchrl only when asked for
    if name in ("DrivingTorchEnv", "make_torchrl_env"):
        from . import torchrl_env

        return getattr(torchrl_env, name)
    if name in ("from_pettingzoo", "PettingZooTorchEnv"):
        from . import pettingzoo_env

        return getattr(pettingzoo_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
