"""Per-agent slicing of the core's (n_agents, ...) observation arrays for the dict views."""
from __future__ import annotations

import numpy as np


def agent_slice(obs: dict, i: int) -> dict:
    """The observation of agent slot `i` (views into the core's arrays, not copies)."""
    return {k: (agent_slice(v, i) if isinstance(v, dict) else v[i]) for k, v in obs.items()}


def agent_info(step, i: int, core) -> dict:
    """infos entry of slot `i`: its events by name and its route progress."""
    from .core import EVENTS

    ev = step.events[i]
    return {
        "events": {name: bool(ev[j]) for j, name in enumerate(EVENTS)},
        "route_progress": float(core.ego.progress[i]),
        "distance_to_goal": float(core.ego.distance_to_goal[i]),
    }


def action_array(actions: dict, agents: list, alive: np.ndarray, space) -> np.ndarray:
    """Collect a dict of per-agent actions into an (n,) array; finished agents are ignored."""
    values = np.zeros(len(agents))
    integral = True
    for i, agent in enumerate(agents):
        if not alive[i]:
            continue
        if agent not in actions:
            raise ValueError(f"no action for live agent {agent!r}; step() needs one action for every "
                             f"agent in env.agents")
        v = actions[agent]
        a = np.asarray(v)
        if a.shape != () or a.dtype.kind not in "iuf" or isinstance(v, bool):
            raise ValueError(f"action {v!r} for agent {agent!r} is not in {space}: expected one integer")
        integral &= a.dtype.kind != "f"
        values[i] = a
    return values.astype(np.int64) if integral else values
