"""The gradient step every script shares: one Adam per part of the model, each clipped on
its own, and the replayed-update loop of the off-policy scripts (DQN and SAC).

SAC's actor, critic and temperature each get their own optimiser (TorchRL's SAC recipe), so
that clipping the critic's large early gradients does not shrink the actor's step, and the
temperature's single parameter is never clipped together with a network.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import nn

OTHER = "other"  # parameters of no named part (e.g. a user loss term's own)


def parts(loss: nn.Module, prefixes: Mapping[str, str | Iterable[str]]) -> dict[str, list[nn.Parameter]]:
    """The loss's trainable parameters split by name: part -> the parameters whose name
    starts with one of its prefixes (after the composed loss's `base.`), the rest in `other`."""
    out: dict[str, list[nn.Parameter]] = {name: [] for name in prefixes}
    out[OTHER] = []
    wanted = {name: (p,) if isinstance(p, str) else tuple(p) for name, p in prefixes.items()}
    for pname, param in loss.named_parameters():
        if not param.requires_grad:
            continue
        bare = pname.removeprefix("base.")
        part = next((name for name, ps in wanted.items() if bare.startswith(ps)), OTHER)
        out[part].append(param)
    return {name: params for name, params in out.items() if params}


class Optimisers:
    """One Adam per part; `step(total)` back-propagates once, clips each part's gradients to
    `max_grad_norm` and steps every optimiser. Saves and loads like one optimiser (a dict of
    the parts' states); a checkpoint saved with a single optimiser over the same parameters
    loads too (its per-parameter state is split among the parts)."""

    def __init__(
        self,
        groups: Mapping[str, list[nn.Parameter]],
        lr: float,
        max_grad_norm: float,
        order: list[nn.Parameter] | None = None,
        part_lrs: Mapping[str, float] | None = None,
    ):
        self.groups = dict(groups)
        self.part_lrs = {k: float(v) for k, v in (part_lrs or {}).items()}  # parts with a learning rate of their own
        unknown = set(self.part_lrs) - set(self.groups)
        if unknown:
            raise ValueError(f"learning rates for {sorted(unknown)}, which are no part of {sorted(self.groups)}")
        self.optims = {
            name: torch.optim.Adam(params, lr=self.part_lrs.get(name, lr)) for name, params in self.groups.items()
        }
        self.max_grad_norm = max_grad_norm
        # the order a single optimiser over all of them had (to load its checkpoints)
        self.order = order if order is not None else [p for params in self.groups.values() for p in params]

    @classmethod
    def for_loss(
        cls,
        loss: nn.Module,
        prefixes: Mapping[str, str | Iterable[str]],
        lr: float,
        max_grad_norm: float,
        part_lrs: Mapping[str, float] | None = None,
    ) -> Optimisers:
        """One optimiser per part of `loss` (see `parts`), at `lr` or the part's own in `part_lrs`."""
        return cls(parts(loss, prefixes), lr, max_grad_norm, order=list(loss.parameters()), part_lrs=part_lrs)

    def set_lr(self, lr: float) -> None:
        """Every part's learning rate to `lr`, but those with one of their own (`part_lrs`)."""
        for name, opt in self.optims.items():
            for group in opt.param_groups:
                group["lr"] = self.part_lrs.get(name, lr)

    @property
    def param_groups(self) -> list[dict]:
        return [g for opt in self.optims.values() for g in opt.param_groups]

    def zero_grad(self) -> None:
        for opt in self.optims.values():
            opt.zero_grad()

    def step(self, total: torch.Tensor) -> None:
        self.zero_grad()
        total.backward()
        for name, opt in self.optims.items():
            torch.nn.utils.clip_grad_norm_(self.groups[name], self.max_grad_norm)
            opt.step()

    def state_dict(self) -> dict:
        return {"parts": {name: opt.state_dict() for name, opt in self.optims.items()}}

    def load_state_dict(self, state: dict) -> None:
        if "parts" in state:
            missing = set(self.optims) ^ set(state["parts"])
            if missing:
                raise ValueError(
                    f"the checkpoint's optimisers are for the parts {sorted(state['parts'])}, this "
                    f"run has {sorted(self.optims)}: resume with the same algorithm and loss terms"
                )
            for name, opt in self.optims.items():
                _check_layout(name, state["parts"][name], self.groups[name])
                opt.load_state_dict(state["parts"][name])
            return
        # one optimiser over every parameter (`order`): each parameter's state goes to its part
        old = state["state"]
        if len(state["param_groups"]) != 1 or len(state["param_groups"][0]["params"]) != len(self.order):
            raise ValueError(
                "the checkpoint's optimiser does not match this run's parameters; resume with the "
                "same algorithm, model and loss terms"
            )
        index = {id(p): i for i, p in enumerate(self.order)}
        for name, opt in self.optims.items():
            old_ids = [index[id(p)] for p in self.groups[name]]
            group = {**state["param_groups"][0], "params": list(range(len(old_ids)))}
            opt.load_state_dict(
                {"state": {i: old[j] for i, j in enumerate(old_ids) if j in old}, "param_groups": [group]}
            )


LAYOUT_HINT = (
    "resume with the same algorithm, model and loss terms. A checkpoint from before per-ego networks were "
    "stacked into one (model.share_params=false) has one optimiser entry per ego's layer: its networks "
    "load for evaluation and the zoo, but its optimiser state does not convert; train a new run"
)


def _check_layout(name: str, saved: dict, params: list[nn.Parameter]) -> None:
    """The saved Adam state of part `name` fits these parameters, or a ValueError that says why not."""
    ids = [i for g in saved["param_groups"] for i in g["params"]]
    if len(ids) != len(params):
        raise ValueError(
            f"the checkpoint's {name!r} optimiser holds {len(ids)} parameters, this run's {len(params)}: {LAYOUT_HINT}"
        )
    for i, p in zip(ids, params, strict=True):
        moment = saved["state"].get(i, {}).get("exp_avg")
        if moment is not None and moment.shape != p.shape:
            raise ValueError(
                f"the checkpoint's {name!r} optimiser has a parameter of shape {tuple(moment.shape)} "
                f"where this run's is {tuple(p.shape)}: {LAYOUT_HINT}"
            )


def replay_updates(loss, optimisers: Optimisers, buffer, target, n: int, counters):
    """`n` updates on transitions sampled from `buffer`, the target networks following each;
    returns the last update's loss outputs."""
    from torchrl.objectives import DQNLoss

    from ..collectors import update_priorities

    squared = isinstance(getattr(loss, "base", loss), DQNLoss)  # DQN writes squared TD errors, SAC absolute ones
    out = None
    for _ in range(n):
        sample = buffer.sample()
        out = loss(sample)
        optimisers.step(loss.total(out))
        update_priorities(buffer, sample, squared)  # prioritised replay: the errors the loss just wrote
        target.step()
        counters.updates += 1
    return out
