"""A worked custom loss term: behaviour cloning towards keep_lane.

    marl-drive train algo=ppo 'loss.extra_terms=[{target: marl_drive.losses.examples.keep_lane_bc, weight: 0.1}]'

It is an ordinary function of the batch; nothing in the library had to change for it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from ..envs.core import LANE_ACTIONS

GROUP = "agents"


def keep_lane_bc(batch: TensorDictBase, *, modules, action: str = "keep_lane") -> torch.Tensor:
    """Mean over live egos of -log pi(keep_lane | o): from the stochastic actor's
    distribution, or from softmax(Q) when the algorithm has only a Q network (DQN)."""
    if action not in LANE_ACTIONS:
        raise ValueError(f"keep_lane_bc: action {action!r} is not a lane action; choose from {LANE_ACTIONS}")
    target = LANE_ACTIONS.index(action)
    actor = modules.get("actor")
    if actor is not None and hasattr(actor, "get_dist"):
        dist = actor.get_dist(batch.copy())
        if not isinstance(dist, torch.distributions.Categorical):
            raise ValueError(
                f"keep_lane_bc needs lane (discrete) actions; this actor's distribution is {type(dist).__name__}"
            )
        logp = dist.logits.log_softmax(-1)[..., target]  # (..., n_agents)
    else:
        qnet = modules["qnet"]
        q = qnet(batch.select(*qnet.in_keys).copy()).get((GROUP, "action_value"))
        logp = q.log_softmax(-1)[..., target]
    mask = batch.get((GROUP, "mask")).to(logp.dtype)
    return -(logp * mask).sum() / mask.sum().clamp_min(1.0)
