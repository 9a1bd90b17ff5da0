"""Any PettingZoo `ParallelEnv` as a TorchRL env in marl_drive's layout, for its trainers.

`from_pettingzoo(env)` gives marl_drive's own envs the array fast path (`DrivingTorchEnv` on
their core) and any other env the generic path here: each step's dicts per agent become
arrays over the fixed slots of `possible_agents`, in the group "agents" the trainers read:
  ("agents", "observation", key)   (N, ...) a Dict space's keys; any other space under "obs"
  ("agents", "action")             (N, ...)
  ("agents", "reward" | "done" | "terminated" | "truncated")   (N, 1)
  ("agents", "mask")               (N,) True for agents in `env.agents` (they act next)
  ("agents", "observed")           (N,) True for the agents the step's observations hold (a
                                   leaving agent's final one included)
  ("agents", "info", "episode_return")   (N,) each agent's reward summed over its episode
  "done" | "terminated" | "truncated"    (1,) every agent has left
An agent that leaves keeps its slot, masked, with zero observation and reward and its done
flags set until the episode ends (the driving view's convention, so the same losses apply).
Every agent must have the same observation and action spaces: the networks are one per
slot stack (shared or per-agent parameters over one input layout).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces as gs
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .torchrl_specs import spec_from_space

GROUP = "agents"
OBS_KEY = "obs"  # the observation key of an env whose agents observe one array (not a Dict)


def _flag(shape) -> Categorical:
    return Categorical(2, shape=shape, dtype=torch.bool)


def check_same_spaces(env) -> tuple[gs.Space, gs.Space]:
    """The one observation and action space every agent of `env` has, or a ValueError naming
    the agents whose spaces differ."""
    agents = list(env.possible_agents)
    if not agents:
        raise ValueError(f"{type(env).__name__}.possible_agents is empty: a ParallelEnv needs at least one agent")
    for what in ("observation_space", "action_space"):
        first = getattr(env, what)(agents[0])
        for a in agents[1:]:
            other = getattr(env, what)(a)
            if other != first:
                raise ValueError(
                    f"{type(env).__name__}: agent {a!r} has {what} {other}, but agent {agents[0]!r} has {first}; "
                    "marl_drive's trainers need one space for every agent (the agents' networks read one input "
                    "layout). Pad them to one space first, e.g. with supersuit.pad_observations_v0 and "
                    "supersuit.pad_action_space_v0, or train the groups of equal agents separately"
                )
    return env.observation_space(agents[0]), env.action_space(agents[0])


class PettingZooTorchEnv(EnvBase):
    """A TorchRL `EnvBase` over any PettingZoo `ParallelEnv` (see the module); batch ()."""

    batch_locked = True

    def __init__(self, env, device="cpu", seed: int | None = None):
        obs_space, act_space = check_same_spaces(env)
        super().__init__(device=device, batch_size=torch.Size(()))
        self.env = env
        self.agent_ids = list(env.possible_agents)
        n = self.n_agents = len(self.agent_ids)
        self._dict_obs = isinstance(obs_space, gs.Dict)
        self._obs_space = obs_space if isinstance(obs_space, gs.Dict) else gs.Dict({OBS_KEY: obs_space})
        self._act_space = act_space
        g = (n,)
        info = Composite(episode_return=Unbounded(g, dtype=torch.float32), shape=g)
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    observation=spec_from_space(self._obs_space, n),
                    mask=_flag(g),
                    observed=_flag(g),
                    info=info,
                    shape=g,
                )
            }
        )
        self.action_spec = Composite({GROUP: Composite(action=spec_from_space(act_space, n), shape=g)})
        self.reward_spec = Composite({GROUP: Composite(reward=Unbounded((n, 1), dtype=torch.float32), shape=g)})
        dones = ("done", "terminated", "truncated")
        self.done_spec = Composite(
            {**{k: _flag((1,)) for k in dones}, GROUP: Composite({k: _flag((n, 1)) for k in dones}, shape=g)}
        )
        self._seed = seed
        self._terminated = np.zeros(n, bool)
        self._truncated = np.zeros(n, bool)
        self._return = np.zeros(n, np.float32)
        self._last: TensorDictBase | None = None
        self._index = {a: i for i, a in enumerate(self.agent_ids)}

    # -- EnvBase ---------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and self._last is not None and _is_partial_reset(tensordict):
            # agents that left ask for a reset, but the episode goes on until every agent has left
            return self._last.exclude((GROUP, "reward")).clone()
        obs, _ = self.env.reset(seed=self._seed)
        self._seed = None
        self._terminated[:] = self._truncated[:] = False
        self._return[:] = 0.0
        return self._output(obs, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy()
        discrete = isinstance(self._act_space, gs.Discrete)
        actions = {a: (int(action[self._index[a]]) if discrete else action[self._index[a]]) for a in self.env.agents}
        obs, rewards, terms, truncs, _ = self.env.step(actions)
        reward = np.zeros(self.n_agents, np.float32)
        for a, r in rewards.items():
            reward[self._index[a]] = r
        for a, t in terms.items():
            self._terminated[self._index[a]] |= bool(t)
        for a, t in truncs.items():
            self._truncated[self._index[a]] |= bool(t) and not self._terminated[self._index[a]]
        self._return += reward
        return self._output(obs, reward)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.env.close()
        super().close(raise_if_closed=raise_if_closed)

    # -- internals -------------------------------------------------------------------
    def _output(self, obs: dict, reward: np.ndarray | None) -> TensorDictBase:
        n = self.n_agents
        live = np.zeros(n, bool)
        for a in self.env.agents:
            live[self._index[a]] = True
        done_now = self._terminated | self._truncated
        live &= ~done_now  # an agent reported done has left, whatever env.agents still says
        rows = [self._index[a] for a in obs]
        observed = np.zeros(n, bool)
        observed[rows] = True
        values = [o if self._dict_obs else {OBS_KEY: o} for o in obs.values()]
        observation = _stack(self._obs_space, values, rows, n)
        term = torch.from_numpy(self._terminated.reshape(n, 1).copy())
        trunc = torch.from_numpy(self._truncated.reshape(n, 1).copy())
        agents = {
            "observation": observation,
            "mask": torch.from_numpy(live),
            "observed": torch.from_numpy(observed),
            "info": {"episode_return": torch.from_numpy(self._return.copy())},
            "done": term | trunc,
            "terminated": term,
            "truncated": trunc,
        }
        if reward is not None:
            agents["reward"] = torch.from_numpy(reward.reshape(n, 1))
        over = not live.any()
        all_term = bool(self._terminated.all())
        out = TensorDict(
            {
                GROUP: TensorDict(agents, batch_size=(n,)),
                "done": torch.tensor([over]),
                "terminated": torch.tensor([over and all_term]),
                "truncated": torch.tensor([over and not all_term]),
            },
            batch_size=(),
        )
        self._last = out
        return out


def _stack(space: gs.Dict, values: list[dict], rows: list[int], n: int) -> dict:
    """Per-agent observations (nested dicts as `space`) -> tensors (n, ...), zeros where absent."""
    out: dict[str, Any] = {}
    for key, sub in space.spaces.items():
        if isinstance(sub, gs.Dict):
            out[key] = _stack(sub, [v[key] for v in values], rows, n)
            continue
        shape = tuple(np.atleast_1d(sub.n)) if isinstance(sub, gs.MultiBinary) else sub.shape
        assert shape is not None, f"observation {key!r} is {sub}: a space without a fixed shape"
        a = np.zeros((n, *shape), sub.dtype)
        for i, v in zip(rows, values, strict=False):
            a[i] = v[key]
        out[key] = torch.from_numpy(a)
    return out


def _is_partial_reset(tensordict: TensorDictBase) -> bool:
    root = tensordict.get("_reset", None)
    if root is not None:
        return not bool(root.any())
    agents = tensordict.get((GROUP, "_reset"), None)
    return agents is not None and not bool(agents.all())


def from_pettingzoo(env, *, device="cpu", seed: int | None = None) -> EnvBase:
    """A PettingZoo `ParallelEnv` (an instance, or a function making one) as a TorchRL env in
    the layout marl_drive's trainers read (group "agents", mask). marl_drive's own env takes
    the array fast path (`DrivingTorchEnv` on its core); any other the generic path
    (`PettingZooTorchEnv`). `seed` seeds the first reset."""
    from pettingzoo import ParallelEnv

    if callable(env) and not isinstance(env, ParallelEnv):
        env = env()
    from .parallel_env import DrivingParallelEnv

    if isinstance(env, DrivingParallelEnv):
        from .torchrl_env import DrivingTorchEnv

        out = DrivingTorchEnv(env.core, device=device)
        if seed is not None:
            out.set_seed(seed)
        return out
    if not isinstance(env, ParallelEnv):
        raise TypeError(
            f"from_pettingzoo: got {type(env).__name__}, not a pettingzoo.ParallelEnv; an AEC env "
            "converts with pettingzoo.utils.conversions.aec_to_parallel(env)"
        )
    return PettingZooTorchEnv(env, device=device, seed=seed)


def resolve_factory(path: str) -> Callable:
    """ "pkg.mod:fn" (or "pkg.mod.fn") -> the function, with an error naming what is missing."""
    module, sep, name = path.partition(":")
    if not sep:
        module, _, name = path.rpartition(".")
    if not module or not name:
        raise ValueError(f"env factory {path!r}: give it as 'package.module:function'")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"env factory {path!r}: cannot import {module!r} ({exc})") from None
    fn = getattr(mod, name, None)
    if not callable(fn):
        raise ValueError(f"env factory {path!r}: {module!r} has no function {name!r}")
    return fn


def make_factory_env(factory: str, *, seed: int | None = None, device="cpu", kwargs: dict | None = None) -> EnvBase:
    """The TorchRL env of a user's ParallelEnv factory ("pkg.mod:make_env", called with
    `kwargs`): what `marl-drive train env.factory=...` builds in each collection worker."""
    env = resolve_factory(factory)(**(kwargs or {}))
    return from_pettingzoo(env, device=device, seed=seed)
