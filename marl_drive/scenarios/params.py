"""Scenario parameters: the ones every scenario has, and checking a user's overrides.

Every parameter has a default; its type is the default's type (`missions` is None or a
list). `resolve` rejects unknown names and wrong types with a ScenarioError that lists the
valid names, so a typo never becomes a silent default.
"""

from __future__ import annotations

import copy
import math
import numbers
from collections.abc import Mapping
from typing import Any

from .errors import ScenarioError
from .spec import EGO_TYPE

DEFAULT_VEHICLE_TYPES = {
    "car": {
        "probability": 0.9,
        "vClass": "passenger",
        "length": 4.5,
        "width": 1.8,
        "accel": 2.6,
        "decel": 4.5,
        "sigma": 0.5,
        "speedFactor": "normc(1,0.1,0.2,2)",
    },
    "van": {
        "probability": 0.1,
        "vClass": "passenger",
        "length": 6.0,
        "width": 2.0,
        "accel": 2.0,
        "decel": 4.0,
        "sigma": 0.5,
        "speedFactor": "normc(0.9,0.1,0.2,2)",
    },
}
DEFAULT_EGO_TYPE = {
    "vClass": "passenger",
    "length": 5.0,
    "width": 1.8,
    "minGap": 2.5,
    "accel": 3.0,
    "decel": 6.0,
    "emergencyDecel": 9.0,
    "sigma": 0.0,
    "speedFactor": 1.0,
    "speedDev": 0.0,
    "color": "1,0.2,0.2",
}


def common_defaults(*, density: float, flow_rate: float, episode_steps: int) -> dict[str, Any]:
    """The parameters every scenario has, with the scenario's own traffic and episode length."""
    return {
        # background vehicles per km of lane placed on the roads at the start
        "density": float(density),
        # background vehicles per hour entering on each entry route (Poisson arrivals)
        "flow_rate": float(flow_rate),
        # background vehicle types: name -> SUMO vType attributes incl. `probability`
        # (the whole dict replaces the default mix)
        "vehicle_types": copy.deepcopy(DEFAULT_VEHICLE_TYPES),
        # SUMO vType attributes of the egos (merged over the defaults, so {"accel": 4} works)
        "ego_type": copy.deepcopy(DEFAULT_EGO_TYPE),
        # None: the scenario's own mission templates, placed for n_agents egos; else a list
        # of Mission (or dicts with Mission's fields), one per ego, used exactly as given
        "missions": None,
        # missions of the vehicles social agents drive from the start (EnvConfig.social_agents),
        # in order; None: the scenario's templates continue after the egos'
        "social_missions": None,
        # env steps before an episode is truncated
        "episode_steps": int(episode_steps),
        # seconds of simulated time per SUMO step
        "step_length": 0.1,
        # SUMO steps per env step
        "action_repeat": 1,
    }


def _type_ok(default: Any, value: Any) -> bool:
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if isinstance(default, Mapping):
        return isinstance(value, Mapping)
    if default is None:  # missions
        return value is None or isinstance(value, (list, tuple))
    return isinstance(value, type(default))


def _type_name(default: Any) -> str:
    if default is None:
        return "None or a list of missions"
    if isinstance(default, float):
        return "a number"
    return {bool: "a bool", int: "an int", str: "a string"}.get(type(default), "a dict")


def resolve(scenario: str, defaults: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """`defaults` updated with `overrides`, after checking their names, types and ranges."""
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise ScenarioError(
            f"unknown parameter(s) {', '.join(map(repr, unknown))} for scenario "
            f"{scenario!r}; valid parameters: {', '.join(sorted(defaults))}"
        )
    params = copy.deepcopy(dict(defaults))
    for name, value in overrides.items():
        default = defaults[name]
        if not _type_ok(default, value):
            raise ScenarioError(
                f"parameter {name!r} of scenario {scenario!r} must be "
                f"{_type_name(default)} (default {default!r}), got "
                f"{type(value).__name__} {value!r}"
            )
        if isinstance(default, float):
            if not math.isfinite(value):
                raise ScenarioError(
                    f"parameter {name!r} of scenario {scenario!r} must be a finite "
                    f"number (default {default!r}), got {value!r}"
                )
            value = float(value)
        elif isinstance(default, int) and not isinstance(default, bool):
            value = int(value)
        elif isinstance(default, Mapping):
            value = copy.deepcopy(dict(value))
        params[name] = value
    if "ego_type" in overrides:  # merged, so that one attribute can be changed alone
        params["ego_type"] = {**DEFAULT_EGO_TYPE, **params["ego_type"]}
    _check_common(scenario, params)
    return params


def check_range(scenario: str, params: Mapping[str, Any], name: str, low: float, high: float | None = None) -> None:
    """Raise unless low <= params[name] (<= high)."""
    value = params[name]
    if not value >= low or (high is not None and not value <= high):  # NaN fails both
        valid = f">= {low}" if high is None else f"between {low} and {high}"
        raise ScenarioError(f"parameter {name!r} of scenario {scenario!r} must be {valid}, got {value!r}")


def _finite(value: Any) -> bool:
    """A finite real number of any type (int, float, numpy), but not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _check_vtype(scenario: str, where: str, attrs: Any) -> None:
    if not isinstance(attrs, Mapping):
        raise ScenarioError(
            f"{where} of scenario {scenario!r} must be a dict of SUMO vType "
            f"attributes, got {type(attrs).__name__} {attrs!r}"
        )
    for key, value in attrs.items():
        if key == "id" or not isinstance(key, str):
            raise ScenarioError(
                f"{where} of scenario {scenario!r}: attribute {key!r} is not "
                "allowed (ids come from the dict keys / EGO_TYPE)"
            )
        if not isinstance(value, (str, bool)) and not _finite(value):
            raise ScenarioError(
                f"{where} attribute {key!r} of scenario {scenario!r} must be a "
                f"string or finite number, got {type(value).__name__} {value!r}"
            )
    for key in ("length", "minGap"):
        if key in attrs and not _finite(attrs[key]):
            raise ScenarioError(
                f"{where} attribute {key!r} of scenario {scenario!r} must be a number (metres), got {attrs[key]!r}"
            )


def _check_common(scenario: str, params: dict[str, Any]) -> None:
    check_range(scenario, params, "density", 0.0, 200.0)
    check_range(scenario, params, "flow_rate", 0.0, 20000.0)
    check_range(scenario, params, "episode_steps", 1)
    check_range(scenario, params, "step_length", 0.001, 10.0)
    check_range(scenario, params, "action_repeat", 1)
    types = params["vehicle_types"]
    if not types:
        raise ScenarioError(
            f"parameter 'vehicle_types' of scenario {scenario!r} needs at least "
            "one type, e.g. {'car': {'probability': 1.0, 'length': 4.5}}"
        )
    for name, attrs in types.items():
        if not isinstance(name, str) or not name or name == EGO_TYPE:
            raise ScenarioError(
                f"vehicle_types of scenario {scenario!r}: bad type name {name!r} "
                f"(a non-empty string other than {EGO_TYPE!r})"
            )
        _check_vtype(scenario, f"vehicle_types[{name!r}]", attrs)
        prob = attrs.get("probability", 1.0)
        if not _finite(prob) or not prob > 0:
            raise ScenarioError(
                f"vehicle_types[{name!r}]['probability'] of scenario {scenario!r} must be a number > 0, got {prob!r}"
            )
    _check_vtype(scenario, "ego_type", params["ego_type"])
