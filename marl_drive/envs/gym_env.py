"""The Gymnasium single-agent view: one ego (`n_agents=1`) of the driving core."""

from __future__ import annotations

import gymnasium as gym

from .factory import make_core
from .spaces import action_array, agent_infos, check_one_scene, split_agents


class DrivingEnv(gym.Env):
    """`gymnasium.make("marl_drive/Driving-v0", scenario="loop", ...)`; settings as make_env."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, scenario="loop", render_mode=None, **kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' (or None) is supported")
        if kwargs.pop("n_agents", 1) != 1:
            raise ValueError("the Gymnasium view drives one ego; use marl_drive.make_env for several")
        check_one_scene(kwargs.get("num_envs", 1), kwargs.get("respawn", False), "Gymnasium")
        self.core = make_core(scenario, n_agents=1, **kwargs)
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        step = self.core.reset(seed)
        return split_agents(step.obs)[0], agent_infos(step, self.core, [0])[0]

    def step(self, action):
        core = self.core
        step = core.step(action_array({"ego_0": action}, core.agent_ids, core.alive, self.action_space))
        return (
            split_agents(step.obs)[0],
            float(step.reward[0]),
            bool(step.terminated[0]),
            bool(step.truncated[0]),
            agent_infos(step, core, [0])[0],
        )

    def render(self):
        """RGB array (H, W, 3) of the whole scene, egos labelled with their ids."""
        return self.core.render()

    def close(self):
        self.core.close()
