"""Observation arrays of the core for libraries that take flat or one-level Dict observations.

The core's observation space is a Dict of kinds, some of them Dicts themselves
(`neighbors`: features + mask). Stable-Baselines3 and RLlib's default models take either
one flat Box or a Dict of plain leaves; these helpers give both for all slots at once.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

SEPARATOR = "/"  # "neighbors/features": a leaf of a nested kind (torch module names forbid ".")


def leaves(space: gym.spaces.Dict, prefix: str = "") -> dict[str, gym.spaces.Box | gym.spaces.MultiBinary]:
    """The leaf spaces of a nested Dict, in the order `gymnasium.spaces.flatten` visits them."""
    out: dict[str, gym.spaces.Box | gym.spaces.MultiBinary] = {}
    for key, sub in space.spaces.items():
        name = f"{prefix}{key}"
        if isinstance(sub, gym.spaces.Dict):
            out.update(leaves(sub, name + SEPARATOR))
        elif isinstance(sub, (gym.spaces.Box, gym.spaces.MultiBinary)):
            out[name] = sub
        else:
            raise TypeError(f"observation leaf {name!r} is {sub}: only Box and MultiBinary leaves are supported")
    return out


def leaf_arrays(obs: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """The core's nested observation dict -> {leaf name: (n, ...) array}."""
    out = {}
    for key, value in obs.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(leaf_arrays(value, name + SEPARATOR))
        else:
            out[name] = value
    return out


class Observations:
    """All slots' observations as one flat float Box (as `gymnasium.spaces.flatten` would make
    each row) or as a one-level Dict of leaves; slots where `keep` is False are zeros."""

    def __init__(self, space: gym.spaces.Dict, flatten: bool):
        self.source = space
        self.leaves = leaves(space)
        self.flatten = bool(flatten)
        self.space: gym.spaces.Box | gym.spaces.Dict
        if self.flatten:
            flat = gym.spaces.flatten_space(space)
            assert isinstance(flat, gym.spaces.Box)  # a Dict of Box and MultiBinary leaves flattens to one Box
            self.space = flat
        else:
            self.space = gym.spaces.Dict(dict(self.leaves))

    def __call__(self, obs: dict, keep: np.ndarray | None = None):
        arrays = leaf_arrays(obs)
        if self.flatten:
            n = len(next(iter(arrays.values())))
            out = np.concatenate(
                [np.asarray(arrays[k]).reshape(n, -1) for k in self.leaves], axis=1, dtype=self.space.dtype
            )
            if keep is not None:
                out[~keep] = 0
            return out
        per_leaf = {}
        for k, s in self.leaves.items():
            a = np.array(arrays[k], dtype=s.dtype)  # a copy: the core updates its arrays in place
            if keep is not None:
                a[~keep] = 0
            per_leaf[k] = a
        return per_leaf

    def zeros(self, n: int):
        if isinstance(self.space, gym.spaces.Box):  # flatten
            return np.zeros((n, *self.space.shape), self.space.dtype)
        # the keys in the Dict space's (sorted) order; its spaces are the leaves themselves
        return {k: np.zeros((n, *self.leaves[k].shape), self.leaves[k].dtype) for k in self.space.spaces}

    def row(self, batch, i: int):
        """Slot i's observation (a copy), as one index of the vector env holds it."""
        if self.flatten:
            return batch[i].copy()
        return {k: v[i].copy() for k, v in batch.items()}
