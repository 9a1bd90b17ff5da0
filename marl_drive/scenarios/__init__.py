"""Scenarios: road networks, background traffic and ego missions, built into SUMO files.

    from marl_drive import scenarios
    scenarios.names()                       # built-in scenario names
    scenarios.scenario_params("merge")      # valid overrides and their defaults
    built = scenarios.build("merge", n_agents=4, density=20.0)
    built = scenarios.build("my_city.sumocfg", n_agents=8, seed=1)

`build` checks everything (name or path, parameters, missions) before any simulation
starts and raises `ScenarioError` naming the bad value and the valid choices.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from pathlib import Path
from typing import Any

from ..constants import MAX_AGENTS, MAX_SOCIAL
from .builtin import BUILTINS
from .cache import read_net
from .custom import CUSTOM_DEFAULTS, build_custom, resolve_path
from .errors import ScenarioError
from .params import resolve
from .placement import check_missions, to_missions
from .spec import EGO_TYPE, BuiltScenario, Mission, ScenarioInfo

__all__ = [
    "names",
    "info",
    "build",
    "scenario_params",
    "Mission",
    "BuiltScenario",
    "ScenarioInfo",
    "EGO_TYPE",
    "ScenarioError",
    "MAX_AGENTS",
]


def names() -> list[str]:
    """The built-in scenario names, sorted."""
    return sorted(BUILTINS)


def _is_path(scenario: str | Path) -> bool:
    return isinstance(scenario, Path) or any(c in scenario for c in "/\\.")


def info(name: str) -> ScenarioInfo:
    """Description and default parameters of a built-in scenario."""
    if not isinstance(name, str) or name not in BUILTINS:
        raise ScenarioError(
            f"unknown scenario {name!r}; built-in scenarios: "
            f"{', '.join(names())}; build() also accepts a path to a SUMO "
            ".net.xml or .sumocfg file"
        )
    return BUILTINS[name]


def scenario_params(scenario: str | Path) -> dict[str, Any]:
    """The parameters `build` accepts for `scenario` (a built-in name or a path), with defaults."""
    if not isinstance(scenario, (str, Path)):
        raise ScenarioError(f"scenario must be a built-in name or a path, got {scenario!r}")
    if _is_path(scenario):
        resolve_path(scenario)
        return copy.deepcopy(CUSTOM_DEFAULTS)
    return copy.deepcopy(dict(info(str(scenario)).defaults))


def build(
    scenario: str | Path, n_agents: int, *, seed: int | None = None, n_social: int = 0, **params: Any
) -> BuiltScenario:
    """Build `scenario` for `n_agents` egos (1..MAX_AGENTS): network, route files and one mission each.

    `scenario` is a built-in name (see `names()`) or a path to a `.net.xml` / `.sumocfg`.
    `params` override the defaults from `scenario_params(scenario)`. `seed` draws the random
    missions of custom networks (built-in missions are fixed); SUMO's own `--seed` is the
    simulation's business. `n_social` more missions are made for vehicles that social
    agents drive (`BuiltScenario.social_missions`): the `social_missions` parameter, or the
    scenario's templates placed after the egos'.
    """
    if not isinstance(n_agents, numbers.Integral) or isinstance(n_agents, bool) or not 1 <= n_agents <= MAX_AGENTS:
        raise ScenarioError(f"n_agents must be an int from 1 to {MAX_AGENTS}, got {n_agents!r}")
    if not isinstance(n_social, numbers.Integral) or isinstance(n_social, bool) or not 0 <= n_social <= MAX_SOCIAL:
        raise ScenarioError(f"n_social must be an int from 0 to {MAX_SOCIAL}, got {n_social!r}")
    if seed is not None and (not isinstance(seed, numbers.Integral) or isinstance(seed, bool)):
        raise ScenarioError(f"seed must be an int or None, got {seed!r}")
    if not isinstance(scenario, (str, Path)):
        raise ScenarioError(
            f"scenario must be a built-in name ({', '.join(names())}) or a path "
            f"to a .net.xml/.sumocfg, got {type(scenario).__name__} {scenario!r}"
        )
    if _is_path(scenario):
        path = resolve_path(scenario)
        name, resolved = str(path), resolve(str(path), CUSTOM_DEFAULTS, params)
        builder = lambda p, n, s: build_custom(path, p, n, s)  # noqa: E731
    else:
        spec = info(scenario)
        name, resolved, builder = spec.name, resolve(spec.name, spec.defaults, params), spec.builder
    n_agents, n_social = int(n_agents), int(n_social)
    seed = None if seed is None else int(seed)
    if n_social == 0:
        return builder(resolved, n_agents, seed)
    if resolved["social_missions"] is not None:  # the user's, checked with the egos' for overlaps
        built = builder(resolved, n_agents, seed)
        given = to_missions(resolved["social_missions"])
        if len(given) < n_social:
            raise ScenarioError(
                f"{len(given)} social_missions given for {n_social} social vehicles; give at "
                f"least {n_social}, or social_missions=None for the scenario's templates"
            )
        every = check_missions(
            read_net(built.net_file), [*built.missions, *given[:n_social]], n_agents + n_social, resolved["ego_type"]
        )
        return dataclasses.replace(built, social_missions=every[n_agents:])
    if resolved["missions"] is not None:
        raise ScenarioError(
            f"scenario {name!r}: missions= is given for the egos, so the {n_social} social "
            "vehicles need social_missions= too (a list of missions, one each)"
        )
    built = builder(resolved, n_agents + n_social, seed)  # the first n_agents are the egos' own
    return dataclasses.replace(built, missions=built.missions[:n_agents], social_missions=built.missions[n_agents:])
