"""The TorchRL view of the driving core: one TensorDict per step, group "agents".

Keys (batch `(n_agents,)` under "agents"):
  ("agents", "observation", kind[, sub])   as `core.observation_space` declares them
  ("agents", "action")                     `core.action_space`, one per slot
  ("agents", "reward")                     (n, 1), 0 for egos finished before the step
  ("agents", "done" | "terminated" | "truncated")  (n, 1), sticky: True until reset
  ("agents", "mask")                       (n,) bool, True while the ego is live (acts next)
  ("agents", "info", "events" | "route_progress" | "distance_to_goal" | "speed" | "episode_return")
  "done" | "terminated" | "truncated"      (1,): every ego is done

The slot of a finished ego stays: on the step it finishes it carries its real final
observation (for bootstrapping after a time-limit), afterwards zeros. Actions for finished
slots are ignored. Core arrays go straight into tensors (no per-agent dicts).
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .config import DEFAULT_OBSERVATIONS
from .core import EVENTS, DrivingCore
from .factory import make_core
from .torchrl_specs import arrays_to_tensors, spec_from_space

GROUP = "agents"
INFO_FIELDS = ("route_progress", "distance_to_goal", "speed", "episode_return")


def _flag(shape) -> Categorical:
    return Categorical(2, shape=shape, dtype=torch.bool)


class DrivingTorchEnv(EnvBase):
    """A TorchRL `EnvBase` over a `DrivingCore` (one SUMO simulation in this process)."""

    batch_locked = True

    def __init__(self, core: DrivingCore, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.core = core
        n = self.n_agents = core.n
        self.agent_ids = list(core.agent_ids)
        info = Composite(events=_flag((n, len(EVENTS))),
                         **{k: Unbounded((n,), dtype=torch.float32) for k in INFO_FIELDS}, shape=(n,))
        self.observation_spec = Composite({GROUP: Composite(
            observation=spec_from_space(core.observation_space, n), mask=_flag((n,)), info=info,
            shape=(n,))})
        self.action_spec = Composite({GROUP: Composite(action=spec_from_space(core.action_space, n),
                                                       shape=(n,))})
        self.reward_spec = Composite({GROUP: Composite(reward=Unbounded((n, 1), dtype=torch.float32),
                                                       shape=(n,))})
        dones = ("done", "terminated", "truncated")
        self.done_spec = Composite({**{k: _flag((1,)) for k in dones},
                                    GROUP: Composite({k: _flag((n, 1)) for k in dones}, shape=(n,))})
        self._seed: int | None = None
        self._terminated = np.zeros(n, bool)
        self._truncated = np.zeros(n, bool)
        self._return = np.zeros(n, np.float32)  # each slot's reward summed since reset
        self._last: TensorDictBase | None = None

    # -- EnvBase ---------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._last is not None and tensordict is not None and self._is_partial_reset(tensordict):
            # per-agent dones ask for a reset, but the episode goes on until every ego is done
            return self._last.clone()
        step = self.core.reset(self._seed)
        self._seed = None
        self._terminated[:] = False
        self._truncated[:] = False
        self._return[:] = 0.0
        return self._output(step, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        step = self.core.step(action.detach().cpu().numpy())
        self._terminated |= step.terminated
        self._truncated |= step.truncated
        self._return += step.reward
        return self._output(step, step.active)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.core.close()
        super().close(raise_if_closed=raise_if_closed)

    # -- internals -------------------------------------------------------------------
    @staticmethod
    def _is_partial_reset(tensordict: TensorDictBase) -> bool:
        root = tensordict.get("_reset", None)
        if root is not None:
            return not bool(root.any())
        agents = tensordict.get((GROUP, "_reset"), None)
        return agents is not None and not bool(agents.all())

    def _output(self, step, active: np.ndarray | None) -> TensorDictBase:
        core, n = self.core, self.n_agents
        keep = None if active is None or active.all() else active
        term = torch.from_numpy(self._terminated.copy()).unsqueeze(-1)
        trunc = torch.from_numpy(self._truncated.copy()).unsqueeze(-1)
        done = term | trunc
        e = core.ego
        info = {"events": torch.from_numpy(step.events.astype(bool, copy=True))}
        info.update({k: torch.from_numpy(np.array(v, np.float32)) for k, v in  # copies: the core updates in place
                     zip(INFO_FIELDS, (e.progress, e.distance_to_goal, e.speed, self._return))})
        agents = {
            "observation": arrays_to_tensors(step.obs, core.observation_space, keep),
            "mask": torch.from_numpy(step.alive.copy()),
            "info": info,
            "reward": torch.from_numpy(np.asarray(step.reward, np.float32)).reshape(n, 1),
            "done": done, "terminated": term, "truncated": trunc,
        }
        if active is None:
            del agents["reward"]  # reset output carries no reward
        all_done, all_term = done.all().reshape(1), term.all().reshape(1)
        out = TensorDict({GROUP: agents, "done": all_done, "terminated": all_term,
                          "truncated": all_done & ~all_term}, batch_size=torch.Size([]))
        out.get(GROUP).batch_size = torch.Size([n])
        self._last = out.exclude((GROUP, "reward"))
        return out


def make_torchrl_env(scenario="loop", *, n_agents: int = 1, action: str = "lane",
                     observations=DEFAULT_OBSERVATIONS, seed: int | None = None, device="cpu",
                     **overrides) -> DrivingTorchEnv:
    """The TorchRL env for `scenario`; arguments as `marl_drive.make_env`.

    SUMO starts at the first reset, so building one (for its specs) is cheap; libsumo
    holds one simulation per process, so close it before starting another.
    """
    return DrivingTorchEnv(make_core(scenario, n_agents=n_agents, action=action,
                                     observations=observations, seed=seed, **overrides), device=device)
