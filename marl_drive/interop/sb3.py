"""A Stable-Baselines3 `VecEnv` on the driving core's arrays: one index per ego slot.

`sb3_vec_env(scenario, n_agents=N, num_envs=K)` gives K * N indices (scene-major: index
k * N + i is ego i of scene k), all stepped by one SUMO step; SB3's policies see every ego
as one environment (parameter sharing). Per index, as SB3 expects:
- `dones[i]` is True on the step index i's ego finishes; `infos[i]["terminal_observation"]`
  holds its final observation and `infos[i]["TimeLimit.truncated"]` says the episode was cut
  by the time limit (or the ego was lost by SUMO) rather than ended by an event, so SB3
  bootstraps from it; `infos[i]["episode"]` = {"r", "l", "t"} (return, live steps, seconds)
  feeds SB3's `ep_rew_mean`; `infos[i]["events"]` is the ego's last events (bool, EVENTS order).
- The index then starts its next episode on its own; the returned observation is that
  episode's first. SUMO inserts a new ego during the next simulation step, so an episode's
  first observation is all zeros (`infos[i]["live"]` False): the ego is about to enter the
  road, its action is ignored and its reward is 0. That state is part of every episode
  (one step with `respawn=True`); SB3 has no per-index mask, so it learns from it as the
  ordinary start state it is.
- `respawn=True` (the default): a finished ego is replaced at once; each scene restarts at
  its time limit. `respawn=False`: a finished ego's index waits, in that same not-live
  start state, until every ego of its scene has finished and the scene restarts (alone;
  all scenes at once by a full reset, whose egos are live at once). Those waiting steps
  are stored by SB3 like any other (zero observation, reward 0), so prefer respawn for
  training; an index never shows its finished ego again, and never reports a done twice.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from ..envs.config import DEFAULT_OBSERVATIONS
from ..envs.core import DrivingCore
from ..envs.factory import make_core
from .arrays import Observations


class DrivingVecEnv(VecEnv):
    """SB3 `VecEnv` over a `DrivingCore` of `num_envs` scenes x `n_agents` egos (see the module)."""

    def __init__(self, core: DrivingCore, flatten: bool = True, render_mode: str | None = None):
        if core.social is not None and core.num_envs > 1:
            raise ValueError(
                "sb3_vec_env: scenes with bubbles or social agents restart together, which this "
                "vector env does not do; use num_envs=1 with bubbles or social agents"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' (or None) is supported")
        self.core = core
        self.n_agents = core.n_agents
        self.scenes = core.num_envs
        self.respawn = core.respawn
        self.observations = Observations(core.observation_space, flatten)
        self.render_mode = render_mode
        n = core.n
        self._actions: np.ndarray | None = None
        self._seed: int | None = None
        self._return = np.zeros(n, np.float64)  # per index: reward of the ego's episode so far
        self._length = np.zeros(n, np.int64)  # live steps of it
        self._start = np.zeros(n, np.float64)
        super().__init__(n, self.observations.space, core.action_space)

    # -- VecEnv ------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next `reset()` (one simulation for every index, so one seed)."""
        if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool)):
            raise ValueError(f"seed({seed!r}): give an int or None")
        self._seed = None if seed is None else int(seed)
        self._seeds = [self._seed] * self.num_envs
        return list(self._seeds)

    def reset(self):
        step = self.core.reset(self._seed)
        self._seed = None
        self._reset_seeds()
        self._return[:] = 0.0
        self._length[:] = 0
        self._start[:] = time.perf_counter()
        live = step.alive
        self.reset_infos = [{"live": bool(v)} for v in live.tolist()]
        return self.observations(step.obs, live)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        core = self.core
        actions = np.asarray(self._actions)
        self._actions = None
        shape = (self.num_envs,) + (self.action_space.shape or ())
        if actions.shape != shape:
            if actions.size == int(np.prod(shape)):
                actions = actions.reshape(shape)  # SB3 sends (n, 1) for Discrete from some policies
            else:
                raise ValueError(f"actions of shape {actions.shape}: expected {shape} (one per index)")
        step = core.step(actions)
        acted = step.active  # (n,) egos live during this step: these indices made a real transition
        finished = acted & (step.terminated | step.truncated)
        reward = np.where(acted, step.reward, 0.0).astype(np.float32)
        final = self.observations(step.obs)  # (n, ...) incl. the final observations of finished egos
        over = core.scene_over.copy()
        if over.all():  # every scene ended: one full reset, whose egos are live at once
            step_obs = core.reset().obs
            self._start[:] = time.perf_counter()
        else:
            step_obs = step.obs
            if over.any():  # the ended scenes restart alone; their egos enter at the next step
                core.reset_scenes(over)
        live = core.alive.copy()
        obs = self.observations(step_obs, live)
        self._return += reward
        self._length += acted
        trunc = step.truncated & ~step.terminated
        now = time.perf_counter()
        infos = [{"live": v} for v in live.tolist()]
        for i in np.flatnonzero(finished).tolist():
            info = infos[i]
            info["terminal_observation"] = self.observations.row(final, i)
            info["TimeLimit.truncated"] = bool(trunc[i])
            info["episode"] = {
                "r": float(self._return[i]),
                "l": int(self._length[i]),
                "t": round(float(now - self._start[i]), 6),
            }
            info["events"] = step.events[i].copy()
        self._return[finished] = 0.0
        self._length[finished] = 0
        self._start[finished] = now
        return obs, reward, finished.copy(), infos

    def close(self) -> None:
        self.core.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Every index shares this one env: its attribute (or the core's), once per index."""
        value = getattr(self, attr_name) if hasattr(self, attr_name) else getattr(self.core, attr_name)
        return [value] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if indices is not None and len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError(
                f"set_attr({attr_name!r}) on some indices: every index shares one simulation, so an "
                "attribute can only be set for all of them (indices=None)"
            )
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Call the shared env's (or the core's) method once; its result for each index asked."""
        target = self if hasattr(self, method_name) else self.core
        result = getattr(target, method_name)(*method_args, **method_kwargs)
        return [result] * len(list(self._get_indices(indices)))

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        """No index is a gymnasium env with wrappers (episode statistics come in `infos`)."""
        return [False] * len(list(self._get_indices(indices)))

    def get_images(self) -> Sequence[np.ndarray | None]:
        image = self.core.render() if self.render_mode == "rgb_array" else None
        return [image] * self.num_envs


def sb3_vec_env(
    scenario="loop",
    *,
    n_agents: int = 1,
    num_envs: int = 1,
    action: str = "lane",
    observations=DEFAULT_OBSERVATIONS,
    seed: int | None = None,
    respawn: bool = True,
    flatten: bool = True,
    render_mode: str | None = None,
    **overrides,
) -> DrivingVecEnv:
    """A Stable-Baselines3 `VecEnv` of `num_envs` scenes x `n_agents` egos in one SUMO
    simulation (one index per ego; see `marl_drive.interop.sb3`). `flatten=True` gives each
    index one float32 Box (`gymnasium.spaces.flatten` of the Dict observation, for
    "MlpPolicy"); `flatten=False` a one-level Dict ("neighbors/features", ...) for
    "MultiInputPolicy". Other arguments as `marl_drive.make_env`. libsumo runs one
    simulation per process: close it before making another."""
    core = make_core(
        scenario,
        n_agents=n_agents,
        action=action,
        observations=observations,
        seed=seed,
        num_envs=num_envs,
        respawn=respawn,
        **overrides,
    )
    return DrivingVecEnv(core, flatten=flatten, render_mode=render_mode)
