"""Per-agent slicing of the core's (n_agents, ...) arrays for the dict views."""

from __future__ import annotations

import numpy as np

from .core import EVENTS


def split_agents(obs: dict) -> list[dict]:
    """Per-slot observations from the core's (n_agents, ...) arrays: views, not copies."""
    # indexing row by row makes the views faster than iterating the array does
    parts = [split_agents(v) if type(v) is dict else list(map(v.__getitem__, range(len(v)))) for v in obs.values()]
    keys = list(obs)
    # one value per key by construction; a strict zip per dict would cost more than the dict
    return [dict(zip(keys, values, strict=False)) for values in zip(*parts, strict=True)]


_NO_EVENTS = dict.fromkeys(EVENTS, False)


def agent_infos(step, core, slots) -> list[dict]:
    """infos entries of `slots`: each agent's events by name and its route progress."""
    events = step.events
    happened = events.any(axis=1).tolist()
    progress = core.ego.progress.tolist()
    to_goal = core.ego.distance_to_goal.tolist()
    return [
        {
            "events": dict(zip(EVENTS, events[i].tolist(), strict=True)) if happened[i] else _NO_EVENTS.copy(),
            "route_progress": progress[i],
            "distance_to_goal": to_goal[i],
        }
        for i in slots
    ]


def action_array(actions: dict, agents: list, alive: np.ndarray, space) -> np.ndarray:
    """Collect a dict of per-agent actions into an (n, *space.shape) array for the core,
    which checks the values; finished agents are ignored."""
    shape = space.shape or ()
    if not shape and len(actions) == len(agents) and np.count_nonzero(alive) == len(agents):
        try:  # the common discrete case: a Python int for every agent, all live
            given = list(map(actions.__getitem__, agents))
        except KeyError:
            pass  # the loop below names the missing agent
        else:
            if set(map(type, given)) == {int}:
                try:
                    return np.array(given, np.int64)
                except OverflowError:
                    pass  # beyond int64: the loop below and the core's check name it
    values = np.zeros((len(agents),) + shape)
    integral = not shape
    for i, agent in enumerate(agents):
        if not alive[i]:
            continue
        if agent not in actions:
            raise ValueError(
                f"no action for live agent {agent!r}; step() needs one action for every agent in env.agents"
            )
        v = actions[agent]
        if type(v) is int and not shape:  # the common discrete case
            values[i] = v
            continue
        a = np.asarray(v)
        if a.shape != shape or a.dtype.kind not in "iuf" or isinstance(v, bool):
            expected = "one integer" if not shape else f"an array of shape {shape}"
            raise ValueError(f"action {v!r} for agent {agent!r} is not in {space}: expected {expected}")
        integral &= a.dtype.kind != "f"
        values[i] = a
    return values.astype(np.int64) if integral else values


def check_one_scene(num_envs, respawn, view: str) -> None:
    """The dict views drive one scene whose agents leave as they finish: num_envs > 1 and
    respawn are for the TorchRL view."""
    if num_envs != 1:
        raise ValueError(
            f"num_envs={num_envs!r}: the {view} view drives one scene; for several scenes in one "
            "simulation use marl_drive.make_torchrl_env(..., num_envs=K)"
        )
    if respawn:
        raise ValueError(
            f"respawn=True: the {view} view ends an agent when it finishes (agents leave "
            "env.agents); for slots that respawn use marl_drive.make_torchrl_env(..., respawn=True)"
        )
