"""Proportional prioritised replay (Schaul et al., 2016) as a TorchRL `Sampler`.

TorchRL has its own `PrioritizedSampler`, but it keeps its priorities in segment trees of
its compiled extension (`torchrl._torchrl`), and that extension does not load beside the
torch builds this project installs (an undefined symbol at import; TorchRL then raises
"SumSegmentTreeFp32 is not available" on the first sample). This sampler keeps the
priorities in a numpy array instead and draws a batch with one cumulative sum and a
binary search: O(buffer size) per batch, about 0.2 ms for 50,000 transitions, which is
small beside an update. It plugs into TorchRL's `TensorDictReplayBuffer` like any sampler:
the buffer tells it which slots were written (`extend`), samples carry `index` and
`priority_weight` (which TorchRL's DQN and SAC losses read as importance weights), and
`update_priority` takes the new TD errors.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchrl.data.replay_buffers.samplers import Sampler


class ProportionalSampler(Sampler):
    """Draws slot i with probability p_i^alpha / sum_j p_j^alpha, where p_i is the last TD
    error the loss reported for it (plus `eps`); a new transition gets the largest priority
    seen so far, or 1 if none was larger (as in the paper), so that it is drawn soon. Each
    sample's `priority_weight` is its importance weight (N P(i))^-beta over the batch's
    largest. TorchRL's losses take the weighted mean over the batch (sum w L / sum w), so
    only the weights' ratios matter there."""

    def __init__(self, capacity: int, alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-6, seed: int = 0):
        if capacity < 1:
            raise ValueError(f"capacity={capacity}: must be at least 1")
        if alpha < 0 or not 0 <= beta <= 1:
            raise ValueError(f"alpha={alpha}, beta={beta}: alpha must be at least 0 and beta within [0, 1]")
        self.capacity, self.alpha, self.beta, self.eps = int(capacity), float(alpha), float(beta), float(eps)
        self._weights = np.zeros(self.capacity)  # priority^alpha per slot
        self._max_priority = 1.0
        self._gen = np.random.default_rng(seed)

    def _slots(self, index) -> np.ndarray:
        return np.asarray(torch.as_tensor(index).reshape(-1).cpu(), dtype=np.int64)

    def add(self, index: int) -> None:
        self.extend(torch.as_tensor([index]))

    def extend(self, index: torch.Tensor) -> None:
        self._weights[self._slots(index)] = self._max_priority**self.alpha

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        n = len(storage)
        if n == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        weights = self._weights[:n]
        cumulative = np.cumsum(weights)
        total = cumulative[-1]
        draws = self._gen.random(batch_size) * total
        slots = np.minimum(np.searchsorted(cumulative, draws, side="right"), n - 1)
        importance = (n * weights[slots] / total) ** -self.beta
        importance /= importance.max()
        return torch.from_numpy(slots), {"priority_weight": torch.from_numpy(importance.astype(np.float32))}

    def update_priority(self, index, priority, *, storage=None) -> None:
        slots = self._slots(index)
        p = np.abs(np.asarray(torch.as_tensor(priority).detach().reshape(-1).cpu(), dtype=np.float64)) + self.eps
        if p.shape != slots.shape:
            raise ValueError(f"update_priority: {slots.size} slots but {p.size} priorities")
        if not np.isfinite(p).all():
            raise ValueError(
                "update_priority: a TD error is not finite (the critic diverged); the last checkpoint "
                "holds the run before it: resume from it with a lower algo.lr or algo.max_grad_norm"
            )
        self._weights[slots] = p**self.alpha
        self._max_priority = max(self._max_priority, float(p.max(initial=0.0)))

    @property
    def default_priority(self) -> float:
        return self._max_priority

    def _empty(self) -> None:
        self._weights[:] = 0.0
        self._max_priority = 1.0

    def state_dict(self) -> dict[str, Any]:
        return {
            "weights": torch.from_numpy(self._weights.copy()),
            "max_priority": self._max_priority,
            "rng": self._gen.bit_generator.state,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "weights" not in state_dict:
            raise ValueError(
                "the checkpoint's replay buffer draws uniformly (it was saved with buffer.prioritized=false): "
                "resume it with buffer.prioritized=false, or start a new run for prioritised replay"
            )
        weights = np.asarray(state_dict["weights"], dtype=np.float64)
        if weights.shape != self._weights.shape:
            raise ValueError(
                f"the checkpoint's prioritised buffer holds {weights.size} slots, this run's {self.capacity}: "
                "resume with the same buffer size"
            )
        self._weights[:] = weights
        self._max_priority = float(state_dict["max_priority"])
        self._gen.bit_generator.state = state_dict["rng"]

    def dumps(self, path) -> None:
        raise NotImplementedError("ProportionalSampler is saved with state_dict(), not dumps()")

    def loads(self, path) -> None:
        raise NotImplementedError("ProportionalSampler is loaded with load_state_dict(), not loads()")

    def __repr__(self) -> str:
        return f"ProportionalSampler(capacity={self.capacity}, alpha={self.alpha}, beta={self.beta})"
