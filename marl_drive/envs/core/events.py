"""Per-ego events of one step, as a boolean array (n_agents, len(EVENTS)), and the dones.

`lost` is SUMO removing or teleporting an ego without a crash or arrival (jam teleport,
a vehicle vanishing after an error): the episode of that ego is cut short, so it is a
truncation, like the time limit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ...constants import EVENTS

EVENT_INDEX = {name: i for i, name in enumerate(EVENTS)}
COLLISION, OFF_ROAD, OFF_ROUTE, WRONG_WAY, NOT_MOVING, REACHED_GOAL, MAX_STEPS, LOST = range(len(EVENTS))
TRUNCATING = np.zeros(len(EVENTS), bool)
TRUNCATING[[MAX_STEPS, LOST]] = True


def terminating_mask(done_on: Mapping[str, bool]) -> np.ndarray:
    """(len(EVENTS),) bool: the events that terminate an ego under the `done_on` criteria."""
    return np.array([bool(done_on.get(name, False)) for name in EVENTS])


def done_masks(events: np.ndarray, terminating: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated), each (n_agents,); never both True for one ego."""
    terminated = (events & terminating).any(axis=1)
    truncated = (events & TRUNCATING).any(axis=1) & ~terminated
    return terminated, truncated
