"""n-step returns for replayed transitions of the `agents` group.

TorchRL's `MultiStep` postproc shifts a batch along time by one done flag for the whole
batch; here every ego of every scene has its own done (egos finish, and with respawn a new
one starts in the same slot, at different steps), so the window is cut per ego. The TD(0)
estimators of TorchRL's DQN and SAC losses read the discount exponent from
`steps_to_next_obs`, so after this a transition's target is
`R_n + gamma^k * (1 - terminated) * V(o_{t+k})` with no change to the losses themselves.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

GROUP = "agents"
STEPS_KEY = (GROUP, "steps_to_next_obs")


def n_step_returns(batch: TensorDictBase, n: int, gamma: float) -> TensorDictBase:
    """A copy of a collected batch `[..., T]` (time last; the group `[..., T, N]`; tensors
    shared, the batch itself left as it is) in which each ego's transition at t carries the
    discounted reward of up to `n` steps, and the `next` entries (observation, done flags,
    mask, info) of the last step of that window.

    The window ends early at the ego's own done (goal, collision, time limit, or its slot's
    last step before a respawn) and at the end of the batch, so it never crosses into
    another ego's trajectory; `steps_to_next_obs` holds its length. `n=1` returns `batch`
    unchanged.
    """
    if n < 1:
        raise ValueError(f"n-step returns need n >= 1, got {n}")
    if n == 1:
        return batch
    batch = batch.clone(False)
    nxt = batch.get(("next", GROUP))
    reward = nxt.get("reward")  # [..., T, N, 1]
    done = nxt.get("done")
    time_dim = batch.ndim - 1
    T = batch.shape[-1]
    summed = torch.zeros_like(reward)
    last = torch.arange(T, device=reward.device).view(*([1] * time_dim), T, 1).expand(done.shape[:-1]).clone()
    open_ = torch.ones_like(done)  # the window still reaches step t + j
    start = last.clone()
    for j in range(n):
        idx = (start + j).clamp_max(T - 1)
        inside = open_ & (start + j < T).unsqueeze(-1)
        summed += torch.where(inside, reward.gather(time_dim, idx.unsqueeze(-1)) * gamma**j, 0.0)
        last = torch.where(inside.squeeze(-1), idx, last)
        open_ = inside & ~done.gather(time_dim, idx.unsqueeze(-1))
    shifted = nxt.exclude("reward").gather(time_dim, last)
    nxt.update(shifted)
    nxt.set("reward", summed)
    batch.set(STEPS_KEY, (last - start + 1).unsqueeze(-1).to(reward.dtype))
    return batch


def use_n_step(loss, n: int) -> None:
    """Point a TD(0) loss's value estimator at the steps written by `n_step_returns`."""
    if n > 1:
        loss.value_estimator.set_keys(steps_to_next_obs=STEPS_KEY)
