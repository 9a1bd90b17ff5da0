"""The PettingZoo ParallelEnv view of the driving core: per-agent dicts.

Agents that finish (terminated or truncated) leave `env.agents`; the episode ends when
every ego is done. Actions for agents that are already done are ignored.
"""

from __future__ import annotations

from pettingzoo import ParallelEnv

from .core import DrivingCore
from .spaces import action_array, agent_infos, check_one_scene, split_agents


class DrivingParallelEnv(ParallelEnv):
    metadata = {"name": "marl_drive_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, core: DrivingCore, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' (or None) is supported")
        check_one_scene(core.config.num_envs, core.config.respawn, "PettingZoo")
        self.core = core
        self.possible_agents = list(core.agent_ids)
        self.agents: list[str] = []
        self.observation_spaces = {a: core.observation_space for a in self.possible_agents}
        self.action_spaces = {a: core.action_space for a in self.possible_agents}
        self.render_mode = render_mode

    def __reduce__(self):
        """A pickled env unpickles as a fresh, not yet reset env with the same settings
        (it holds a live SUMO, which cannot travel); only envs from `make_env` can."""
        recipe = getattr(self, "_recipe", None)
        if recipe is None:
            raise TypeError(
                "this DrivingParallelEnv was not built by marl_drive.make_env, so it cannot be "
                "pickled; pickle a function that calls make_env instead"
            )
        return _rebuild, recipe

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def reset(self, seed=None, options=None):
        step = self.core.reset(seed)
        self.agents = list(self.possible_agents)
        agents = self.possible_agents
        obs = dict(zip(agents, split_agents(step.obs), strict=True))
        infos = dict(zip(agents, agent_infos(step, self.core, range(len(agents))), strict=True))
        return obs, infos

    def step(self, actions):
        core = self.core
        unknown = actions.keys() - self.observation_spaces.keys()
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {sorted(unknown)}; agents are {self.possible_agents}")
        step = core.step(action_array(actions, self.possible_agents, core.alive, core.action_space))
        agents = self.possible_agents
        reward, term, trunc = step.reward.tolist(), step.terminated.tolist(), step.truncated.tolist()
        per_slot = split_agents(step.obs)
        active = step.active.tolist()
        if all(active):  # the common case: every slot acted, in slot order
            slots: list[int] | range = range(len(agents))
            names = agents
        else:
            slots = [i for i, on in enumerate(active) if on]
            names = [agents[i] for i in slots]
            per_slot = [per_slot[i] for i in slots]
            reward, term, trunc = ([v[i] for i in slots] for v in (reward, term, trunc))
        # every list has one entry per name by construction (a strict zip costs more than the dict)
        obs = dict(zip(names, per_slot, strict=False))
        rewards = dict(zip(names, reward, strict=False))
        terms = dict(zip(names, term, strict=False))
        truncs = dict(zip(names, trunc, strict=False))
        infos = dict(zip(names, agent_infos(step, core, slots), strict=False))
        self.agents = [a for a, on in zip(agents, step.alive.tolist(), strict=True) if on]
        return obs, rewards, terms, truncs, infos

    def social_stats(self) -> dict:
        """Social vehicles (bubbles, social agents) this episode, apart from the egos: see
        `DrivingCore.social_stats`. The egos' observations, rewards and infos do not include them."""
        return self.core.social_stats()

    def state(self):
        raise NotImplementedError("a global state is not provided; use each agent's observation")

    def render(self):
        """RGB array (H, W, 3) of the whole scene, egos labelled with their ids."""
        return self.core.render()

    def close(self):
        self.core.close()


def _rebuild(scenario, kwargs):
    from .. import make_env

    return make_env(scenario, **kwargs)
