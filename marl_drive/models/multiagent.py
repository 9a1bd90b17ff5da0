"""Networks over the agent axis: one set of parameters for every ego, or one per ego.

`PerAgent` applies a per-agent module along the agent axis; `MultiAgentNet` is encoder +
head for every agent, with an optional centralised view (each agent's head also sees every
agent's encoded observation: MAPPO's critic).
"""
from __future__ import annotations

import copy
from typing import Callable, Sequence

import torch
from torch import nn

from .encoders import Leaf, ObservationEncoder, mlp


class PerAgent(nn.Module):
    """`make()`'s module applied to each agent slot, shared or one copy per agent.

    Inputs have shape (..., n_agents, *event_shape); `event_dims` gives len(event_shape)
    of each input. Outputs are (..., n_agents, n_out).
    """

    def __init__(self, make: Callable[[], nn.Module], n_agents: int, share_params: bool,
                 event_dims: Sequence[int]):
        super().__init__()
        self.n_agents, self.share_params = n_agents, share_params
        self.event_dims = tuple(event_dims)
        if share_params:
            self.net = make()
        else:
            first = make()  # copies re-initialised independently
            self.nets = nn.ModuleList([first] + [_reinit(copy.deepcopy(first)) for _ in range(n_agents - 1)])

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.share_params:
            return self.net(*inputs)
        outs = [net(*(x.select(x.ndim - 1 - d, i) for x, d in zip(inputs, self.event_dims)))
                for i, net in enumerate(self.nets)]
        return torch.stack(outs, -2)


def _reinit(module: nn.Module) -> nn.Module:
    for m in module.modules():
        if hasattr(m, "reset_parameters") and m is not module:
            m.reset_parameters()
    return module


class MultiAgentNet(nn.Module):
    """Per-agent leaves -> (..., n_agents, n_out): `ObservationEncoder` then an MLP head.

    centralised: each agent's head reads its own features and every agent's (flattened),
    so a shared centralised critic still tells the agents apart.
    """

    def __init__(self, leaves: list[Leaf], n_out: int, n_agents: int, *, share_params: bool,
                 centralised: bool = False, hidden: int = 128, depth: int = 2, cnn_channels: int = 16):
        super().__init__()
        self.n_agents, self.centralised = n_agents, centralised
        encoder = lambda: ObservationEncoder(leaves, hidden=hidden, depth=1, cnn_channels=cnn_channels)  # noqa: E731
        n_feat = encoder().n_features
        self.encoder = PerAgent(encoder, n_agents, share_params, [len(leaf.shape) for leaf in leaves])
        n_head = n_feat * (1 + n_agents) if centralised else n_feat
        self.head = PerAgent(lambda: mlp(n_head, n_out, hidden=hidden, depth=depth - 1), n_agents,
                             share_params, [1])

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(*inputs)  # (..., n, F)
        if self.centralised:
            everyone = feats.flatten(-2).unsqueeze(-2).expand(*feats.shape[:-1], -1)  # (..., n, n*F)
            feats = torch.cat([feats, everyone], -1)
        return self.head(feats)
