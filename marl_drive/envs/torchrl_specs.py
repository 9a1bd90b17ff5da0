"""Gymnasium spaces of one agent -> TorchRL specs batched over the agent slots.

Generic on purpose: the TorchRL view builds every spec from `core.observation_space` and
`core.action_space`, so a new observation kind or action type needs no change here.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces as gs
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Categorical, Composite, MultiCategorical, TensorSpec, Unbounded

_TORCH_DTYPES = {
    np.dtype(k): v
    for k, v in {
        "float16": torch.float16,
        "float32": torch.float32,
        "float64": torch.float64,
        "int8": torch.int8,
        "int16": torch.int16,
        "int32": torch.int32,
        "int64": torch.int64,
        "uint8": torch.uint8,
        "bool": torch.bool,
    }.items()
}


def torch_dtype(dtype) -> torch.dtype:
    try:
        return _TORCH_DTYPES[np.dtype(dtype)]
    except KeyError:
        raise ValueError(
            f"numpy dtype {np.dtype(dtype)} has no TorchRL counterpart; "
            f"supported: {sorted(str(d) for d in _TORCH_DTYPES)}"
        ) from None


def spec_from_space(space: gs.Space, n_agents: int, batch: tuple = ()) -> TensorSpec:
    """The spec of `space` for `n_agents` slots: shape (*batch, n_agents, *space.shape).

    Box -> Bounded (finite bounds) or Unbounded, keeping the dtype; Discrete -> Categorical;
    MultiDiscrete -> MultiCategorical; MultiBinary -> Binary (the space's dtype, int8);
    Dict -> Composite (nested, batch (n_agents,)).
    """
    lead = batch
    batch = (*lead, n_agents)
    if isinstance(space, gs.Dict):
        return Composite({k: spec_from_space(v, n_agents, lead) for k, v in space.spaces.items()}, shape=batch)
    if isinstance(space, gs.Box):
        shape, dtype = batch + space.shape, torch_dtype(space.dtype)
        if np.isfinite(space.low).all() and np.isfinite(space.high).all():
            low = torch.as_tensor(np.array(np.broadcast_to(space.low, space.shape))).to(dtype).expand(shape)
            high = torch.as_tensor(np.array(np.broadcast_to(space.high, space.shape))).to(dtype).expand(shape)
            return Bounded(low=low.clone(), high=high.clone(), shape=shape, dtype=dtype)
        return Unbounded(shape=shape, dtype=dtype)
    if isinstance(space, gs.Discrete):
        if int(space.start) != 0:
            raise ValueError(f"{space}: Discrete spaces must start at 0 for TorchRL's Categorical")
        return Categorical(int(space.n), shape=batch, dtype=torch.int64)
    if isinstance(space, gs.MultiDiscrete):
        return MultiCategorical(torch.as_tensor(space.nvec), shape=batch + space.shape, dtype=torch.int64)
    if isinstance(space, gs.MultiBinary):
        return Binary(shape=batch + tuple(np.atleast_1d(space.n)), dtype=torch_dtype(space.dtype))
    raise ValueError(
        f"no TorchRL spec for the gymnasium space {space!r}; supported: Box, Discrete, "
        "MultiDiscrete, MultiBinary and Dict of those"
    )


def arrays_to_tensors(arrays, space: gs.Space, keep: np.ndarray | None = None, shape: tuple | None = None):
    """Core arrays (dict kind -> (n, ...) array, nested for Dict spaces) -> tensors, the slot
    axis reshaped to `shape` (e.g. (scenes, agents)) when given.

    Zero copy where the dtype already matches; slots where `keep` is False are zeroed
    (a copy). Keys follow `space`, so kinds the space does not declare are not passed on.
    """
    if isinstance(space, gs.Dict):
        return {k: arrays_to_tensors(arrays[k], sub, keep, shape) for k, sub in space.spaces.items()}
    a = np.asarray(arrays, dtype=space.dtype)
    if keep is not None:
        a = np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, a.dtype.type(0))
    if shape is not None:
        a = a.reshape(tuple(shape) + a.shape[1:])
    return torch.from_numpy(a)


def fast_tensordict(source: dict, batch_size) -> TensorDict:
    """A TensorDict of `source` (nested dicts of tensors whose leading dims are
    `batch_size`) without the constructor's per-entry checks: the per-step output of the
    TorchRL view, whose shapes the specs already fix. Uses tensordict's `_new_unsafe`
    (what TorchRL's own envs use), or the checked constructor where it is missing."""
    batch_size = torch.Size(batch_size)
    if _NEW_UNSAFE is None:
        return TensorDict(source, batch_size=batch_size)
    return _NEW_UNSAFE(source, batch_size=batch_size)


_NEW_UNSAFE = getattr(TensorDict, "_new_unsafe", None)
