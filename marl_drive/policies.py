"""Baseline policies for the dict views: zoo agents behind `policy(obs) -> actions`.

A policy is a callable `policy(obs: dict[agent, observation]) -> dict[agent, action]`, so it
drives a PettingZoo env directly. `make_policy` wraps a zoo agent (`marl_drive.zoo`): it
stacks the live agents' observations into one batch, calls the agent once and splits the
actions back. `random` and `keep_lane` are the zoo's `random-v0` and `keep_lane-v0`
(`keep_lane` with continuous or steering-rate actions follows the current lane's waypoints
by pure pursuit at 80 % of the speed limit; it needs the `ego` and `waypoints`
observations). `sumo` is `sumo-v0`: making it hands every ego of the env to SUMO's own
car-following and lane-change models (`DrivingCore.set_sumo_driven`), the expert reference;
its actions are ignored. Any other zoo name works too; an agent marked `sumo_driven` always
hands the egos to SUMO.
"""

from __future__ import annotations

import difflib

import numpy as np

from . import zoo

POLICIES = ("random", "keep_lane", "sumo")
ZOO_NAMES = {"random": "random-v0", "keep_lane": "keep_lane-v0", "sumo": "sumo-v0"}


class ZooPolicy:
    """Dict-in, dict-out adapter over one batched zoo agent."""

    def __init__(self, agent):
        self.agent = agent
        self.discrete = agent.action == "lane"
        self.kinds = tuple(agent.observations)  # only what the agent reads is stacked

    def __call__(self, obs: dict) -> dict:
        if not obs:
            return {}
        agents = list(obs)
        first = obs[agents[0]]
        # an agent that reads nothing still gets one kind, which carries the batch size
        kinds = self.kinds or (next((k for k, v in first.items() if not isinstance(v, dict)), next(iter(first))),)
        actions = self.agent.act(zoo.stack_observations([{k: obs[a][k] for k in kinds} for a in agents]))
        if self.discrete:
            return dict(zip(agents, actions.tolist(), strict=True))  # python ints
        return dict(zip(agents, actions, strict=True))


def is_known(name: str) -> bool:
    """Whether `name` is a baseline (POLICIES), a registered zoo agent or a zoo file/module
    reference ("...:..."), i.e. a name `make_policy` accepts."""
    zoo_name = ZOO_NAMES.get(name, name)
    return name in POLICIES or ":" in zoo_name or zoo_name in zoo.names()


def make_policy(name: str, env, seed: int | None = None) -> ZooPolicy:
    """A policy for the PettingZoo `env` (its action type decides the actions): a baseline
    name from POLICIES or any zoo agent name; `seed` seeds the agent (reset(seed)). A
    `sumo_driven` agent hands all of the env's egos to SUMO (and any other agent takes
    them back)."""
    zoo_name = ZOO_NAMES.get(name, name)
    if not is_known(name):
        close = difflib.get_close_matches(name, [*POLICIES, *zoo.names()], n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(
            f"unknown policy {name!r}; {hint}choose one of {list(POLICIES)} or a zoo agent "
            f"({', '.join(zoo.names())}; marl-drive zoo list)"
        )
    try:
        agent = zoo.make(zoo_name, env=env)
    except ValueError as exc:
        raise ValueError(f"policy {name!r}: {exc}") from None
    agent.reset(seed)
    core = zoo.core_of(env)
    core.set_sumo_driven(np.full(core.n, bool(agent.sumo_driven)))
    return ZooPolicy(agent)
