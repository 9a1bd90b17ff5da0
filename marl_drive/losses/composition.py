"""Losses composed from terms: reweight a TorchRL loss's terms, add your own.

    loss = ComposedLoss(ppo_loss(actor, critic), weights={"loss_entropy": 2.0},
                        extra=[Term("bc", keep_lane_bc, weight=0.1)])
    out = loss(batch)            # TensorDict: every weighted "loss_*" entry (and the base's others)
    total = loss.total(out)      # their sum, to backpropagate

A term is a function of the batch returning a scalar tensor (or a TensorDict of "loss_*"
scalars, like a LossModule), or an nn.Module doing the same (its parameters are trained
with the rest). From a config: `loss.extra_terms=[{target: mypkg.mod.fn, weight: 0.1}]`
(see `terms_from_config`).
"""

from __future__ import annotations

import functools
import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn


@dataclass
class Term:
    """An extra loss term: `fn(batch)` gives a scalar (or a TensorDict of "loss*" scalars),
    multiplied by `weight` and returned as `loss_<name>`."""

    name: str
    fn: Callable[[TensorDictBase], Any]
    weight: float = 1.0


@dataclass
class TermConfig:
    """A config entry of `loss.extra_terms`: `target` is "package.module.name" of a function
    `fn(batch, *, modules, **kwargs)` or of a class `Cls(*, modules, **kwargs)` (nn.Module);
    `modules` are the networks being trained (see `terms_from_config`)."""

    target: str
    weight: float = 1.0
    name: str | None = None
    kwargs: dict = field(default_factory=dict)


class ComposedLoss(nn.Module):
    """A loss module `base` (a TorchRL loss) with its "loss*" terms multiplied by `weights`
    (term name -> factor) and the `extra` terms added; `total(out)` sums every "loss*" entry.
    Extra terms that are nn.Modules are registered, so their parameters train with the rest."""

    def __init__(self, base: nn.Module, weights: Mapping[str, float] | None = None, extra: Sequence[Term] = ()):
        super().__init__()
        self.base = base
        self.weights = dict(weights or {})
        self.extra = list(extra)
        names = [t.name for t in self.extra]
        if len(set(names)) != len(names):
            raise ValueError(f"extra loss terms need distinct names, got {names}")
        self.extra_modules = nn.ModuleList(t.fn for t in self.extra if isinstance(t.fn, nn.Module))
        self._checked = False

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        out = self.base(batch)
        base_terms = [k for k in out.keys() if k.startswith("loss")]
        if not self._checked:
            unknown = set(self.weights) - set(base_terms)
            if unknown:
                raise ValueError(
                    f"loss.weights names unknown term(s) {sorted(unknown)}; this loss's terms are "
                    f"{base_terms} (extra terms take their own weight)"
                )
            self._checked = True
        for k in base_terms:
            if k in self.weights:
                out.set(k, out.get(k) * self.weights[k])
        for term in self.extra:
            value = term.fn(batch)
            if isinstance(value, TensorDictBase):
                for k, v in value.items():
                    if k.startswith("loss"):
                        out.set(
                            f"loss_{term.name}_{k[len('loss_') :]}" if k != "loss" else f"loss_{term.name}",
                            v * term.weight,
                        )
            else:
                out.set(f"loss_{term.name}", torch.as_tensor(value) * term.weight)
        return out

    @staticmethod
    def total(out: TensorDictBase) -> torch.Tensor:
        return sum(v for k, v in out.items() if k.startswith("loss"))

    # pass through what the training scripts use on the base loss
    @property
    def value_estimator(self):
        return self.base.value_estimator


class LossNetwork:
    """A network as a TorchRL loss trains it: `net(td)` runs `loss.<name>` with the loss's
    own parameters `loss.<name>_params`, the ones in `loss.parameters()` and so in the
    optimiser, and gradients through it reach them.

    SACLoss (and DiscreteSACLoss) with `num_qvalue_nets=2` trains stacked, re-sampled copies
    of the Q network it is given; that module's own parameters are never updated. `index`
    picks one copy of stacked parameters (the first twin by default; `copies` says how
    many); networks a loss uses as they are (DQN's, PPO's) have no copies and ignore it.
    Not an nn.Module, so a term that keeps it registers no parameters a second time.
    """

    def __init__(self, loss: nn.Module, name: str = "qvalue_network", index: int = 0):
        self.loss, self.name, self.index = loss, name, index
        self.module = getattr(loss, name)
        if self.copies and not -self.copies <= index < self.copies:
            raise ValueError(f"{type(loss).__name__} has {self.copies} copies of {name}, no index {index}")

    @property
    def copies(self) -> int:
        """How many stacked copies of the parameters the loss trains (0: a single set)."""
        params = getattr(self.loss, f"{self.name}_params")
        return int(params.batch_size[0]) if params.batch_dims else 0

    @property
    def params(self) -> TensorDictBase:
        params = getattr(self.loss, f"{self.name}_params")
        return params[self.index] if params.batch_dims else params

    @property
    def in_keys(self):
        return self.module.in_keys

    @property
    def out_keys(self):
        return self.module.out_keys

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        with self.params.to_module(self.module):
            return self.module(td)

    def __repr__(self) -> str:
        return f"LossNetwork({type(self.loss).__name__}.{self.name}, index={self.index})"


def resolve_target(path: str):
    """'package.module.attr' -> the object; errors name the path and what failed."""
    module_name, _, attr = path.rpartition(".")
    if not module_name:
        raise ValueError(f"loss term target {path!r}: give 'package.module.name'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"loss term target {path!r}: cannot import {module_name!r} ({exc})") from exc
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"loss term target {path!r}: module {module_name!r} has no {attr!r}") from None


def terms_from_config(entries: Sequence[Mapping | TermConfig], modules: Mapping[str, Any]) -> list[Term]:
    """Build `Term`s from config entries; `modules` (actor, critic, qnet, loss ...) is passed
    to every target as `modules=` so it can run the networks being trained. The training
    scripts hand: DQN {qnet, loss}, PPO {actor, critic, loss}, SAC {actor, qnet, loss}, where
    SAC's qnet is a `LossNetwork` of the loss's trained first Q twin (the module given to
    SACLoss is never trained), and `loss` the algorithm's TorchRL loss itself."""
    terms = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, TermConfig):
            entry = dict(entry)
            unknown = set(entry) - set(TermConfig.__dataclass_fields__)
            if unknown:
                raise ValueError(
                    f"loss.extra_terms[{i}] has unknown key(s) {sorted(unknown)}; "
                    f"valid: {list(TermConfig.__dataclass_fields__)}"
                )
            entry = TermConfig(**entry)
        target = resolve_target(entry.target)
        name = entry.name or entry.target.rpartition(".")[2]
        if inspect.isclass(target):
            fn = target(modules=modules, **entry.kwargs)
        elif callable(target):
            fn = functools.partial(target, modules=modules, **entry.kwargs)
        else:
            raise ValueError(f"loss.extra_terms[{i}].target {entry.target!r} is not callable")
        terms.append(Term(name, fn, float(entry.weight)))
    return terms
