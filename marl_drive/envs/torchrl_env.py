"""The TorchRL view of the driving core: one TensorDict per step, group "agents".

Unbatched (`num_envs=None`, the default): batch `()`, one scene. Batched (`num_envs=K`):
batch `(K,)`, one entry per scene of the simulation. With B the batch shape and N egos:
  ("agents", "observation", kind[, sub])   (*B, N, ...) as `core.observation_space` declares them
  ("agents", "action")                     `core.action_space`, one per slot
  ("agents", "reward")                     (*B, N, 1), 0 for egos finished before the step
  ("agents", "done" | "terminated" | "truncated")  (*B, N, 1)
  ("agents", "mask")                       (*B, N) bool, True while the ego is live (acts next)
  ("agents", "observed")                   (*B, N) bool, True where the slot holds an ego's observation:
                                           the live egos and, on the step it finishes, an ego's final one
  ("agents", "info", "events" | "route_progress" | "distance_to_goal" | "speed" | "episode_return")
  "done" | "terminated" | "truncated"      (*B, 1): the scene's episode is over

A finished ego's slot carries its real final observation on the step it finishes (for
bootstrapping after a time-limit), afterwards zeros; its dones stay True until its scene
resets. With `respawn=True` a finished slot is refilled at once: the step after it
finishes the slot is not live (mask False: SUMO inserts the new ego), then the new ego's
trajectory starts; per-slot dones are True only on the step an ego finishes and a scene
ends at its time limit. Batched, a reset with a root "_reset" entry (as collectors send)
restarts the finished scenes alone (`DrivingCore.reset_scenes`): the restarted scenes'
slots are not live until the next step brings their first observations. Actions for
slots that are not live are ignored. Core arrays go straight into tensors.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .config import DEFAULT_OBSERVATIONS
from .core import EVENTS, DrivingCore
from .core.social_outcomes import OUTCOMES
from .factory import make_core
from .torchrl_specs import arrays_to_tensors, fast_tensordict, spec_from_space

GROUP = "agents"
INFO_FIELDS = ("route_progress", "distance_to_goal", "speed", "episode_return")
SOCIAL_FIELDS = ("driven",) + OUTCOMES  # per step: driven_steps and the outcomes of driven vehicles


def _flag(shape) -> Categorical:
    return Categorical(2, shape=shape, dtype=torch.bool)


class DrivingTorchEnv(EnvBase):
    """A TorchRL `EnvBase` over a `DrivingCore` (one SUMO simulation in this process)."""

    batch_locked = True

    def __init__(self, core: DrivingCore, device="cpu", batched: bool | None = None):
        batched = core.num_envs > 1 if batched is None else bool(batched)
        if core.num_envs > 1 and not batched:
            raise ValueError(f"a core of {core.num_envs} scenes needs the batched view (batch ({core.num_envs},))")
        self.batched = batched
        B = (core.num_envs,) if batched else ()
        super().__init__(device=device, batch_size=torch.Size(B))
        self.core = core
        n = self.n_agents = core.n_agents
        self.num_envs = core.num_envs
        self.agent_ids = [f"ego_{i}" for i in range(n)]
        g = (*B, n)
        info = Composite(
            events=_flag((*g, len(EVENTS))), **{k: Unbounded(g, dtype=torch.float32) for k in INFO_FIELDS}, shape=g
        )
        groups = {
            GROUP: Composite(
                observation=spec_from_space(core.observation_space, n, B),
                mask=_flag(g),
                observed=_flag(g),
                info=info,
                shape=g,
            )
        }
        if core.social is not None:  # vehicles zoo agents drove in the step, and their outcomes
            groups["social"] = Composite({k: Unbounded((*B, 1), dtype=torch.float32) for k in SOCIAL_FIELDS}, shape=B)
        self.observation_spec = Composite(groups, shape=B)
        self.action_spec = Composite(
            {GROUP: Composite(action=spec_from_space(core.action_space, n, B), shape=g)}, shape=B
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded((*g, 1), dtype=torch.float32), shape=g)}, shape=B
        )
        dones = ("done", "terminated", "truncated")
        self.done_spec = Composite(
            {**{k: _flag((*B, 1)) for k in dones}, GROUP: Composite({k: _flag((*g, 1)) for k in dones}, shape=g)},
            shape=B,
        )
        self._shape = g
        self._seed: int | None = None
        slots = core.n
        self._terminated = np.zeros(slots, bool)
        self._truncated = np.zeros(slots, bool)
        self._return = np.zeros(slots, np.float32)  # each slot's reward summed over its ego's episode
        self._last: TensorDictBase | None = None
        self._social_last: dict | None = None  # the social fleet's counts at the last output

    # -- EnvBase ---------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        core = self.core
        if tensordict is not None and core.sim.running and self._last is not None:
            if self.batched and core.social is None:  # (scenes with social vehicles restart together)
                scenes = tensordict.get("_reset", None)
                if scenes is not None:  # restart the finished scenes alone
                    mask = scenes.reshape(self.num_envs, -1).any(-1).cpu().numpy()
                    step = core.reset_scenes(mask)
                    slots = mask[core.scene]
                    self._terminated[slots] = self._truncated[slots] = False
                    self._return[slots] = 0.0
                    return self._output(step, None)
            elif self._is_partial_reset(tensordict):
                # per-agent dones ask for a reset, but the episode goes on until every ego is done
                return self._last.exclude((GROUP, "reward")).clone()
        step = core.reset(self._seed)
        self._seed = None
        self._terminated[:] = False
        self._truncated[:] = False
        self._return[:] = 0.0
        return self._output(step, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        a = action.detach().cpu().numpy()
        step = self.core.step(a.reshape((self.core.n,) + a.shape[len(self._shape) :]))
        if self.core.respawn:  # a slot is done on the step its ego finishes; a new ego follows
            self._return[self._terminated | self._truncated] = 0.0
            self._terminated[:] = step.terminated
            self._truncated[:] = step.truncated
            time_up = self.core.scene_over[self.core.scene]
            self._truncated |= time_up & ~step.terminated  # the scene is over: every slot is done
        else:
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
        core, g = self.core, self._shape
        B = g[:-1]
        observed = step.alive.copy() if active is None else (active | step.alive)
        keep = None if observed.all() else observed
        term = torch.from_numpy(self._terminated.reshape(*g, 1).copy())
        trunc = torch.from_numpy(self._truncated.reshape(*g, 1).copy())
        done = term | trunc
        e = core.ego
        info = {"events": torch.from_numpy(step.events.reshape(*g, -1).astype(bool, copy=True))}
        fields = [e.progress, e.distance_to_goal, e.speed, self._return]
        waiting = core.pending | core.waiting  # slots whose new ego SUMO has not inserted yet
        if waiting.any():  # carry nothing of the ego before (finished egos keep their last values)
            fields = [np.where(waiting, 0.0, v) for v in fields[:3]] + [fields[3]]
        # copies: the core updates in place
        info.update(
            {k: torch.from_numpy(np.array(v, np.float32).reshape(g)) for k, v in zip(INFO_FIELDS, fields, strict=True)}
        )
        agents = {
            "observation": arrays_to_tensors(step.obs, core.observation_space, keep, g),
            "mask": torch.from_numpy(step.alive.reshape(g)),
            "observed": torch.from_numpy(observed.reshape(g)),
            "info": info,
            "done": done,
            "terminated": term,
            "truncated": trunc,
        }
        if active is not None:  # reset output carries no reward
            agents["reward"] = torch.from_numpy(np.asarray(step.reward, np.float32).reshape(*g, 1))
        # the scene's episode is over: every ego done (with respawn: its time limit)
        over = torch.from_numpy(core.scene_over.reshape(*B, 1).copy())
        all_term = term.all(-2)
        root = {
            GROUP: fast_tensordict(agents, g),
            "done": over,
            "terminated": over & all_term,
            "truncated": over & ~all_term,
        }
        if core.social is not None:
            stats = core.social.stats
            last = self._social_last if active is not None else None
            keys = ("driven_steps",) + OUTCOMES
            values = [stats[k] - (last[k] if last else 0) for k in keys] if active is not None else [0] * len(keys)
            self._social_last = {k: stats[k] for k in keys}
            root["social"] = fast_tensordict(
                {f: torch.full((*B, 1), float(v)) for f, v in zip(SOCIAL_FIELDS, values, strict=True)}, B
            )
        out = fast_tensordict(root, B)
        self._last = out
        return out


def make_torchrl_env(
    scenario="loop",
    *,
    n_agents: int = 1,
    action: str = "lane",
    observations=DEFAULT_OBSERVATIONS,
    seed: int | None = None,
    device="cpu",
    num_envs: int | None = None,
    **overrides,
) -> DrivingTorchEnv:
    """The TorchRL env for `scenario`; arguments as `marl_drive.make_env`.

    `num_envs=K` puts K scenes in the one simulation and batches the env `(K,)` (also for
    K=1); the default `None` is one scene, unbatched. SUMO starts at the first reset, so
    building one (for its specs) is cheap; libsumo holds one simulation per process, so
    close it before starting another.
    """
    core = make_core(
        scenario,
        n_agents=n_agents,
        action=action,
        observations=observations,
        seed=seed,
        num_envs=1 if num_envs is None else num_envs,
        **overrides,
    )
    return DrivingTorchEnv(core, device=device, batched=num_envs is not None)
