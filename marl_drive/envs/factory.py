"""From user arguments to a `DrivingCore`: resolve the scenario, validate every setting, make
the zoo agents of the bubbles and social agents (the core is handed them: it never imports
the zoo)."""

from __future__ import annotations

from .. import scenarios
from ..constants import OBSERVATION_KINDS
from ..scenarios.scenes import replicate
from .config import DEFAULT_OBSERVATIONS, EnvConfig, split_overrides
from .core import DrivingCore
from .core import observations as obs_lib
from .core.actions import agent_interface
from .core.core import scene_gap
from .social import social_items


def make_core(
    scenario="loop",
    *,
    n_agents: int = 1,
    action: str = "lane",
    observations=DEFAULT_OBSERVATIONS,
    seed: int | None = None,
    **overrides,
) -> DrivingCore:
    """Build the array core; every error here is raised before SUMO starts."""
    params = scenarios.scenario_params(scenario)
    env_kw, scenario_kw = split_overrides(overrides, params, str(scenario))
    config = EnvConfig(n_agents=n_agents, action=action, observations=observations, seed=seed, **env_kw)
    check_agents(config)
    built = scenarios.build(scenario, n_agents, seed=seed, n_social=config.n_social, **scenario_kw)
    return DrivingCore(
        built, config, replicate(built, config.num_envs, scene_gap(config)), social_agents=make_agents(config, built)
    )


def check_agents(config: EnvConfig) -> None:
    """Every zoo name of the bubbles and social agents exists and can emit the env's action type."""
    if not (config.bubbles or config.social_agents):
        return
    from .. import zoo

    for where, i, item in social_items(config):
        try:
            spec = zoo.info(item.agent)
        except ValueError as exc:
            raise ValueError(f"{where}[{i}].agent: {exc}") from None
        if config.action not in spec.actions:
            raise ValueError(
                f"{where}[{i}].agent: zoo agent {item.agent!r} cannot emit {config.action!r} "
                f"actions (the env's action type); it emits {list(spec.actions)}"
            )


def make_agents(config: EnvConfig, built) -> dict | None:
    """One zoo agent per distinct name of the bubbles and social agents (None without any),
    made for the env's action type; they may read every observation kind."""
    names = list(dict.fromkeys(item.agent for _, _, item in social_items(config)))
    if not names:
        return None
    from .. import zoo

    space = obs_lib.spaces(
        OBSERVATION_KINDS,
        config.neighbors,
        config.waypoints,
        config.occupancy_size,
        config.rgb_size,
        config.junction_foes,
    )
    interface = agent_interface(config, built, OBSERVATION_KINDS, space)
    agents = {}
    for name in names:
        try:
            agents[name] = zoo.make(name, action=config.action, **interface)
        except ValueError as exc:
            raise ValueError(f"social zoo agent {name!r}: {exc}") from None
    return agents
