"""Training metrics of a collected batch, and the counting of frames and episodes."""

from __future__ import annotations

from tensordict import TensorDictBase

from ..envs.core import EVENTS
from ..envs.torchrl_env import GROUP
from .run import Counters

MASK = (GROUP, "mask")


def count_batch(counters: Counters, batch: TensorDictBase) -> None:
    """Count a collected batch: its frames (a step of one scene each), the iteration, and the
    episodes that ended in it (every True of the root ("next", "done"), whatever the batch's
    dims: (T,), (workers, T), (num_envs, T) ...)."""
    counters.frames += batch.numel()
    counters.iterations += 1
    counters.episodes += episodes_ended(batch)


def episodes_ended(batch: TensorDictBase) -> int:
    """Episodes that ended in a batch: one per True of the root ("next", "done")."""
    return int(batch.get(("next", "done")).sum())


def episode_metrics(batch: TensorDictBase) -> dict:
    """Training metrics of a collected batch: episodes that ended in it (return per ego,
    success / collision / off-road rates per ego) and the reward per live agent-step."""
    nxt = batch.get("next")
    live = batch.get(MASK)
    reward = nxt.get((GROUP, "reward")).squeeze(-1)
    out = {"reward_per_agent_step": float(reward[live].mean()) if live.any() else None}
    ended = nxt.get("done").squeeze(-1)  # (...,) the whole episode ended at this step
    if ended.any():
        out["episode_return"] = float(nxt.get((GROUP, "info", "episode_return"))[ended].mean())
        out["episodes"] = episodes_ended(batch)
    events = nxt.get((GROUP, "info", "events"), None)  # (..., n, E): True on the step it happened
    finished = nxt.get((GROUP, "done")).squeeze(-1) & live  # egos that finished at this step
    if events is not None and finished.any():  # (a user's PettingZoo env has no driving events)
        for name in ("reached_goal", "collision", "off_road"):
            out[f"rate_{name}"] = float(events[..., EVENTS.index(name)][finished].float().mean())
    social = nxt.get("social", None)  # vehicles zoo agents drive, apart from the egos
    if social is not None:
        out["social_driven_per_step"] = float(social.get("driven").mean())
        for name in ("collision", "off_road", "reached_goal", "lost"):
            out[f"social_{name}"] = int(social.get(name).sum())
    return out
