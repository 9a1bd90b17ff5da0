"""Reward: a weighted sum of named terms, each an (n_agents,) array.

Built-in terms: `progress` (route metres gained this step), `speeding` (metres driven
above the lane's speed limit this step: (speed - limit) x dt where positive), `collision`, `off_road` and
`goal` (1.0 on the step the event happens), and `time_out` (1.0 on the step an ego reaches
the time limit without ending otherwise on that step). A user adds a term as a function of the
`StepContext` (see `EnvConfig.reward_terms`) without editing the library.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from .events import COLLISION, MAX_STEPS, OFF_ROAD, REACHED_GOAL
from .observations import EgoState
from .sim import VehicleTable


@dataclass
class StepContext:
    """What a reward term can look at after a step. Arrays are (n_agents, ...)."""

    ego: EgoState
    table: VehicleTable
    events: np.ndarray  # (n, len(EVENTS)) bool, see marl_drive.envs.core.events.EVENTS
    progress_delta: np.ndarray  # (n,) route metres gained this step
    active: np.ndarray  # (n,) bool: egos that acted this step
    actions: np.ndarray  # (n,) the actions applied this step
    dt: float  # seconds per env step


# the built-in terms that are events (`time_out` is paid only to egos that did not end otherwise: kernels.settle)
_EVENT_TERMS = {"collision": COLLISION, "off_road": OFF_ROAD, "goal": REACHED_GOAL, "time_out": MAX_STEPS}


class Reward:
    """The weights of the configured terms: the built-in ones are summed in the step's one
    pass over the slots (`kernels.settle`, from `event_weights`, `progress_weight` and
    `speeding_weight`), the
    user's terms added after it."""

    def __init__(self, weights: Mapping[str, float], user_terms: Mapping[str, Callable], n_events: int):
        self.event_weights = np.zeros(n_events)
        for name, idx in _EVENT_TERMS.items():
            self.event_weights[idx] = weights.get(name, 0.0)
        self.progress_weight = weights.get("progress", 0.0)
        self.speeding_weight = weights.get("speeding", 0.0)
        self.user_terms = [(name, fn, weights[name]) for name, fn in user_terms.items() if weights[name] != 0.0]

    def add_user_terms(self, ctx: StepContext, total: np.ndarray) -> np.ndarray:
        """`total` (the built-in terms, zero where not active) plus the user's terms."""
        if not self.user_terms:
            return total
        n = len(total)
        total = total.astype(float)
        for name, fn, weight in self.user_terms:
            value = np.asarray(fn(ctx), dtype=float)
            if value.shape not in ((n,), ()):
                raise ValueError(
                    f"reward term {name!r} returned shape {value.shape}; expected ({n},), one value per agent"
                )
            total = total + weight * value
            if not np.isfinite(total).all():
                raise ValueError(f"reward term {name!r} returned a value that is not finite: {value}")
        total[~ctx.active] = 0.0
        return total.astype(np.float32)
