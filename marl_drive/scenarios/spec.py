"""What a scenario is, as data: the road network, the background traffic, the ego missions.

A scenario is described by plain values (`ScenarioInfo` + parameters). Building it for a
given number of egos (`marl_drive.scenarios.build`) writes SUMO inputs, runs netconvert
once per distinct network (cached by content hash) and returns a `BuiltScenario`, the only
thing the simulation core reads.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

EGO_TYPE = "marl_ego"
"""SUMO vType id of ego vehicles; every built scenario's route files define it."""


@dataclass(frozen=True)
class Mission:
    """One ego's task: start on `route[0]`, follow `route`, reach `goal_pos` on `route[-1]`.

    `start_pos` and `goal_pos` are metres from the start of their edge. `goal_pos=None`
    is an endless mission (drive until the time limit), as on the loop.
    """

    route: tuple[str, ...]
    start_lane: int = 0
    start_pos: float = 10.0
    goal_pos: float | None = None
    start_speed: float = 0.0

    def __post_init__(self) -> None:
        if not self.route:
            raise ValueError("a mission needs a non-empty route (a list of SUMO edge ids)")
        object.__setattr__(self, "route", tuple(str(e) for e in self.route))


@dataclass(frozen=True)
class BuiltScenario:
    """A scenario ready to simulate: files on disk, one mission per ego, time settings."""

    name: str
    net_file: Path
    route_files: tuple[Path, ...]  # background traffic and vTypes (EGO_TYPE included)
    missions: tuple[Mission, ...]  # one per ego, placed so that no two overlap
    step_length: float = 0.1  # seconds per SUMO step
    episode_steps: int = 1000  # env steps before truncation
    action_repeat: int = 1  # SUMO steps per env step
    sumo_args: tuple[str, ...] = ()  # extra SUMO command-line options
    params: Mapping[str, Any] = field(default_factory=dict)  # resolved scenario parameters
    social_missions: tuple[Mission, ...] = ()  # vehicles driven by zoo agents from the start


@dataclass(frozen=True)
class ScenarioInfo:
    """A built-in scenario: its name, a one-line description, default parameters, builder.

    `builder(params, n_agents, seed)` returns a `BuiltScenario`; `params` is `defaults`
    updated with the user's overrides (already validated against `defaults`' keys).
    """

    name: str
    description: str
    defaults: Mapping[str, Any]
    builder: Callable[[dict, int, int | None], BuiltScenario]
