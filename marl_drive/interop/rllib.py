"""An RLlib `MultiAgentEnv` on the driving core's arrays (RLlib's current API stack).

Agents are the egos `ego_0 .. ego_{N-1}` of one scene. As RLlib expects: every live ego has
an observation after each step; an ego that finishes gets its final observation with
`terminateds[id]` or `truncateds[id]` True (a time limit truncates) and then leaves (no more
entries); `__all__` ends the episode when every ego has finished. Observations are built for
all egos at once, flattened to one float32 Box per ego (`gymnasium.spaces.flatten` of the
Dict observation, what RLlib's default models take) or, with `flatten=False`, a one-level
Dict. `rllib_env(config)` is the env creator RLlib calls with its `env_config`; the name
`"marl_drive"` is registered with Ray Tune on import (and by `register()`), so `PPOConfig().environment("marl_drive",
env_config={...})` works. Map agents to a shared policy or one per ego with
`policy_mapping_fn` (see docs/interop.md).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from ..envs.config import DEFAULT_OBSERVATIONS
from ..envs.core import DrivingCore
from ..envs.factory import make_core
from .arrays import Observations

ENV_NAME = "marl_drive"


class DrivingMultiAgentEnv(MultiAgentEnv):
    """RLlib `MultiAgentEnv` over a one-scene `DrivingCore` (see the module)."""

    def __init__(self, core: DrivingCore, flatten: bool = True):
        super().__init__()
        if core.num_envs != 1 or core.respawn:
            raise ValueError(
                f"rllib_env: num_envs={core.num_envs}, respawn={core.respawn}: an RLlib episode is one "
                "scene whose egos leave as they finish; run more scenes as RLlib env runners "
                "(config.env_runners(num_env_runners=k)), one SUMO each"
            )
        self.core = core
        self.observations = Observations(core.observation_space, flatten)
        self.possible_agents = [f"ego_{i}" for i in range(core.n_agents)]
        self.agents = []
        self.observation_spaces = {a: self.observations.space for a in self.possible_agents}
        self.action_spaces = {a: core.action_space for a in self.possible_agents}
        self._discrete = core.action_space.shape == ()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        step = self.core.reset(seed)
        self.agents = list(self.possible_agents)
        obs = self.observations(step.obs)
        return self._per_agent(obs, np.flatnonzero(step.alive)), {a: {} for a in self.agents}

    # RLlib types the argument dict[AgentID, Any] (AgentID = Hashable); this env's agent ids are str
    def step(self, action_dict: Mapping[str, object]):  # type: ignore[override]
        core = self.core
        shape = core.action_space.shape
        assert shape is not None  # a Box or a Discrete action space
        actions = np.zeros((core.n,) + shape, np.int64 if self._discrete else np.float32)
        for a, v in action_dict.items():
            actions[int(a[4:])] = v  # "ego_3" -> slot 3; actions of finished egos are not asked for
        step = core.step(actions)
        acted = np.flatnonzero(step.active)
        obs = self._per_agent(self.observations(step.obs), acted)
        names = [self.possible_agents[i] for i in acted.tolist()]
        reward, term, trunc = step.reward.tolist(), step.terminated.tolist(), step.truncated.tolist()
        rewards = {a: reward[i] for a, i in zip(names, acted.tolist(), strict=False)}
        terminateds = {a: term[i] for a, i in zip(names, acted.tolist(), strict=False)}
        truncateds = {a: trunc[i] for a, i in zip(names, acted.tolist(), strict=False)}
        self.agents = [self.possible_agents[i] for i in np.flatnonzero(step.alive).tolist()]
        over = not self.agents
        terminateds["__all__"] = over and bool(step.terminated[acted].all())
        truncateds["__all__"] = over and not terminateds["__all__"]
        return obs, rewards, terminateds, truncateds, {a: {} for a in names}

    def close(self) -> None:
        self.core.close()

    def _per_agent(self, batch, slots: np.ndarray) -> dict:
        return {self.possible_agents[i]: self.observations.row(batch, i) for i in slots.tolist()}


def rllib_env(config: Mapping | None = None) -> DrivingMultiAgentEnv:
    """The env creator RLlib calls with `env_config`: keys `scenario` (default "loop"),
    `n_agents`, `action`, `observations`, `seed`, `flatten` and any env setting or scenario
    parameter of `marl_drive.make_env`. Each env runner adds its `worker_index` to `seed`,
    so runners drive different episodes."""
    worker = int(getattr(config, "worker_index", 0) or 0)  # RLlib's EnvContext carries it
    config = dict(config or {})
    flatten = config.pop("flatten", True)
    scenario = config.pop("scenario", "loop")
    seed = config.pop("seed", None)
    if seed is not None:
        seed = int(seed) + 1000 * worker
    core = make_core(
        scenario,
        n_agents=int(config.pop("n_agents", 1)),
        action=config.pop("action", "lane"),
        observations=tuple(config.pop("observations", DEFAULT_OBSERVATIONS)),
        seed=seed,
        **config,
    )
    return DrivingMultiAgentEnv(core, flatten=flatten)


def register() -> None:
    """Register `rllib_env` with Ray Tune as "marl_drive". Importing this module does it;
    call it again after starting another Ray instance in the same process (Tune keeps the
    names in the running cluster, so a new one does not know them)."""
    from ray.tune.registry import register_env

    register_env(ENV_NAME, rllib_env)


register()
