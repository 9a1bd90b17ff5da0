"""From user arguments to a `DrivingCore`: resolve the scenario, validate every setting."""
from __future__ import annotations

from .. import scenarios
from .config import DEFAULT_OBSERVATIONS, EnvConfig, split_overrides
from ..scenarios.scenes import replicate
from .core import DrivingCore
from .core.core import scene_gap


def make_core(scenario="loop", *, n_agents: int = 1, action: str = "lane",
              observations=DEFAULT_OBSERVATIONS, seed: int | None = None, **overrides) -> DrivingCore:
    """Build the array core; every error here is raised before SUMO starts."""
    params = scenarios.scenario_params(scenario)
    env_kw, scenario_kw = split_overrides(overrides, params, str(scenario))
    config = EnvConfig(n_agents=n_agents, action=action, observations=observations, seed=seed, **env_kw)
    built = scenarios.build(scenario, n_agents, seed=seed, n_social=config.n_social, **scenario_kw)
    return DrivingCore(built, config, replicate(built, config.num_envs, scene_gap(config)))
