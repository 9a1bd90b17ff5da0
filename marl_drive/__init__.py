"""marl_drive: multi-agent reinforcement learning for driving in real SUMO traffic."""

from __future__ import annotations

import gymnasium as _gym

from . import scenarios
from .envs import (
    DEFAULT_OBSERVATIONS,
    DrivingEnv,
    DrivingParallelEnv,
    EnvConfig,
    SimulationError,
    StepContext,
    make_core,
)

__version__ = "0.1.0"


def make_env(
    scenario="loop",
    *,
    n_agents: int = 1,
    action: str = "lane",
    observations=DEFAULT_OBSERVATIONS,
    seed: int | None = None,
    render_mode: str | None = None,
    record=None,
    view=None,
    **overrides,
) -> DrivingParallelEnv:
    """The PettingZoo ParallelEnv for `scenario` (a built-in name or a .net.xml/.sumocfg path).

    `overrides` are environment settings (see `EnvConfig`) or scenario parameters (see
    `marl_drive.scenarios.scenario_params(scenario)`); an unknown name is an error.
    `render_mode="rgb_array"` makes `env.render()` return an image of the whole scene.
    `record=DIR` writes every episode into the folder DIR (`marl_drive.replay`, docs/recording.md);
    `view=True` (or a port, or "HOST:PORT") serves a live view of the running env in the browser
    (`env.core.live.url`, docs/viewer.md).
    """
    from .envs.spaces import check_one_scene

    check_one_scene(overrides.get("num_envs", 1), overrides.get("respawn", False), "PettingZoo")
    env = DrivingParallelEnv(
        make_core(scenario, n_agents=n_agents, action=action, observations=observations, seed=seed, **overrides),
        render_mode=render_mode,
    )
    _tap(env.core, record, view)
    # pickling (cloudpickle-based vectorisers such as SuperSuit's) rebuilds a fresh env
    env._recipe = (
        scenario,
        dict(
            n_agents=n_agents,
            action=action,
            observations=observations,
            seed=seed,
            render_mode=render_mode,
            record=record,
            **overrides,
        ),
    )  # a copy serves no live view
    return env


def make_torchrl_env(
    scenario="loop",
    *,
    n_agents: int = 1,
    action: str = "lane",
    observations=DEFAULT_OBSERVATIONS,
    seed: int | None = None,
    device="cpu",
    record=None,
    view=None,
    **overrides,
):
    """The TorchRL `EnvBase`: batch (num_envs,) scenes, group "agents" of shape (num_envs, n_agents);
    arguments as `make_env`, plus `num_envs` (scenes in one simulation) and `respawn`.
    `record=DIR` writes every episode of every scene into the folder DIR (one file each);
    `view=True` (or a port, or "HOST:PORT") serves a live view of scene 0 in the browser."""
    from .envs.torchrl_env import make_torchrl_env as make

    env = make(
        scenario, n_agents=n_agents, action=action, observations=observations, seed=seed, device=device, **overrides
    )
    _tap(env.core, record, view)
    return env


def _tap(core, record, view) -> None:
    """Recording (`record=DIR`) and the live view (`view=...`) of an env's core, if asked for."""
    if record is not None:
        from .replay import record as start_recording

        start_recording(core, record)
    if view is not None and view is not False:
        from .replay import view as start_view

        start_view(core, view)


if "marl_drive/Driving-v0" not in _gym.registry:
    _gym.register("marl_drive/Driving-v0", entry_point="marl_drive.envs.gym_env:DrivingEnv")

__all__ = [
    "DrivingEnv",
    "DrivingParallelEnv",
    "EnvConfig",
    "SimulationError",
    "StepContext",
    "make_env",
    "make_torchrl_env",
    "scenarios",
    "__version__",
]
