"""Networks over the agent axis: one set of parameters for every ego, or one per ego.

`PerAgent` applies a per-agent module along the agent axis; `MultiAgentNet` is encoder +
head for every agent, with an optional centralised view (each agent's head also sees every
agent's encoded observation: MAPPO's critic).

One network per ego is evaluated as ONE vectorised call, not a loop over the egos: the N
networks' parameters are stacked along a leading agent dim (real `nn.Parameter`s, so
optimisers, `state_dict`, `TensorDict.from_module` and deep-copied target networks see
them) and the network runs once on the inputs as they come, (..., n_agents, *event_shape),
exactly as a shared network does: its code treats the agent dim as one more leading batch
dim, and keeps it the innermost of them when it merges them (reshape(-1, ...) does). Its
Linear layers become one batched matmul over the agents (`torch.baddbmm`) and its Conv2d
layers one grouped convolution over the agents; on the CPU, where oneDNN's grouped kernels
are about twice as slow, the convolutions instead run agent by agent inside the layer (see
`_StackedConv2d`, `_StackedConvs`). A module with other parameterised layers runs under
`torch.vmap` over the agent axis instead (`torch.func.functional_call` with the stacked
parameters); both read the same stacked parameters.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Callable, Sequence
from functools import reduce

import torch
import torch.nn.functional as F
from torch import nn

from .encoders import Leaf, ObservationEncoder, mlp


class PerAgent(nn.Module):
    """`make()`'s module applied to each agent slot, shared or one per agent.

    Inputs have shape (..., n_agents, *event_shape); `event_dims` gives len(event_shape)
    of each input. Outputs are (..., n_agents, n_out).

    share_params: one module, `self.net` (state-dict keys `net.*`).
    Otherwise `self.stack`: `make()`'s module whose every parameter and buffer has a
    leading agent dim of size n_agents (keys `stack.*`, e.g. `stack.0.weight` of shape
    (n_agents, out, in)); each agent's slice is initialised as its own `make()`. State
    dicts of the old layout (one module per agent, `nets.<i>.*`) are converted on load.
    One agent's network: `agent_module(i)` (views of the stack; `nets` lists them all, where
    the old ModuleList was) and `agent_state_dict(i)` (its weights in `make()`'s layout).

    method: how independent networks run. "batched": Linear and Conv2d layers stacked
    (`_StackedLinear`, `_StackedConv2d`), the module called once on the inputs as they are;
    "vmap": `torch.vmap` of `torch.func.functional_call` over the agents (any module);
    "auto": batched when every parameterised layer is a Linear or a zero-padded Conv2d.
    """

    def __init__(
        self,
        make: Callable[[], nn.Module],
        n_agents: int,
        share_params: bool,
        event_dims: Sequence[int],
        method: str = "auto",
    ):
        super().__init__()
        if method not in ("auto", "batched", "vmap"):
            raise ValueError(f"method={method!r}: one of 'auto', 'batched', 'vmap'")
        self.n_agents, self.share_params = n_agents, share_params
        self.event_dims = tuple(event_dims)
        if share_params:
            self.method = "shared"
            self.net = make()
            return
        nets = [make() for _ in range(n_agents)]  # each agent initialised as its own make()
        batchable = _batchable(nets[0])
        if method == "batched" and not batchable:
            raise ValueError(
                f"method='batched': {type(nets[0]).__name__} has layers other than Linear and "
                "zero-padded Conv2d with parameters or buffers; use method='vmap'"
            )
        self.method = "vmap" if method == "vmap" or not batchable else "batched"
        self.stack = _stacked(nets, batched=self.method == "batched")
        self._param_names = tuple(name for name, _ in self.stack.named_parameters())
        self._buffer_names = tuple(name for name, _ in self.stack.named_buffers())
        self.register_load_state_dict_pre_hook(_from_per_agent_layout)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.share_params:
            return self.net(*inputs)
        if self.method == "batched":
            return self.stack(*inputs)
        # the tensors are read now: TorchRL's loss modules swap their own in
        params = {name: _get(self.stack, name) for name in self._param_names}
        buffers = {name: _get(self.stack, name) for name in self._buffer_names}
        in_dims = tuple(x.ndim - 1 - d for x, d in zip(inputs, self.event_dims, strict=True))
        out = torch.vmap(self._one_agent, in_dims=(0, 0, *in_dims), out_dims=0)(params, buffers, *inputs)
        return out.movedim(0, -2)

    def _one_agent(self, params: dict, buffers: dict, *inputs: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(self.stack, (params, buffers), inputs, tie_weights=False)

    # -- one agent's network ----------------------------------------------------------
    def agent_module(self, i: int) -> nn.Module:
        """Agent i's network as a module of `make()`'s layout whose parameters are views
        of the stacked ones (writes go through; gradients flow to the stack). Not for
        saving: its state dict is empty; see `agent_state_dict`."""
        if self.share_params:
            return self.net
        if not -self.n_agents <= i < self.n_agents:
            raise IndexError(f"agent {i} of {self.n_agents}")
        return _view(self.stack, i)

    @property
    def nets(self) -> list[nn.Module]:
        """Every agent's network (views, see `agent_module`), as the old ModuleList had them."""
        if self.share_params:
            raise AttributeError("a shared PerAgent has one network, `net`")
        return [self.agent_module(i) for i in range(self.n_agents)]

    def agent_state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """Agent i's weights (copies) in the layout of `make()`'s module (keys without `stack.`)."""
        if self.share_params:
            return self.net.state_dict()
        return {name: value[i].clone() for name, value in self.stack.state_dict().items()}


class _StackedLinear(nn.Linear):
    """nn.Linear of n agents: weight (n, out, in), bias (n, out). Input (..., n, in) or
    (b * n, in), the agent innermost of the leading dims; output of the same leading shape."""

    unstacked = nn.Linear

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, lead = self.weight.shape[0], x.shape[:-1]
        x = x.reshape(-1, n, x.shape[-1]).transpose(0, 1)  # (n, b, in), a view when it can be
        tensors = (x, self.weight, self.bias)
        if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors):
            y = _BatchedLinear.apply(*tensors)  # (n, b, out)
        else:  # rollouts: the same matmul without the autograd.Function's overhead
            y = _BatchedLinear.forward(*tensors)
        return y.transpose(0, 1).reshape(*lead, y.shape[-1])

    def reset_parameters(self) -> None:
        for i in range(self.weight.shape[0]):
            self.unstacked.reset_parameters(_view(self, i))

    def extra_repr(self) -> str:
        return f"n_agents={self.weight.shape[0]}, {super().extra_repr()}"


class _BatchedLinear(torch.autograd.Function):
    """y[a] = x[a] @ w[a].T + b[a] for every agent a: x (n, b, in), w (n, out, in), b (n, out)
    or None. Autograd's own bmm backward would hand back the weight's gradient transposed,
    (n, in, out) seen as (n, out, in), and accumulating it into the weight's layout is a
    strided copy that took longer than the matmuls for a centralised head; here it is
    computed in the weight's layout. vmap-able (TorchRL vmaps twin Q networks)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        w = weight.transpose(-1, -2)
        return torch.bmm(x, w) if bias is None else torch.baddbmm(bias.unsqueeze(-2), x, w)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = torch.bmm(grad, weight) if ctx.needs_input_grad[0] else None
        grad_w = torch.bmm(grad.transpose(-1, -2), x) if ctx.needs_input_grad[1] else None
        grad_b = grad.sum(-2) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b


class _StackedConv2d(nn.Conv2d):
    """nn.Conv2d of n agents: weight (n, out, in / groups, kh, kw), bias (n, out). Input
    (b * n, C, H, W) or (..., n, C, H, W), the agent innermost of the leading dims; output
    of the same leading shape.

    One grouped convolution over the agents (n * groups groups) off the CPU, or with
    `grouped = True`. On the CPU oneDNN's grouped kernels take about twice as long as the
    same work done as n plain convolutions (benchmarks/models_vectorised.py), so there the
    agents' slices are convolved one after the other within this layer's call (and a
    Sequential of convolutions runs agent by agent through all of them: `_StackedConvs`).
    """

    unstacked = nn.Conv2d
    grouped: bool | None = None  # None: grouped off the CPU

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, lead, (c, h, w) = self.weight.shape[0], x.shape[:-3], x.shape[-3:]
        if _grouped(self, x):  # (b, n * C, H, W) -> (b, n * out, H', W')
            bias = None if self.bias is None else self.bias.flatten()
            y = F.conv2d(
                x.reshape(-1, n * c, h, w),
                self.weight.flatten(0, 1),
                bias,
                self.stride,
                self.padding,
                self.dilation,
                n * self.groups,
            )
            return y.reshape(*lead, -1, *y.shape[-2:])
        ys = [
            self.agent_forward(xi, *p)
            for xi, p in zip(x.reshape(-1, n, c, h, w).unbind(1), self.per_agent(), strict=True)
        ]
        y = torch.stack(ys, 1)  # (b, n, out, H', W')
        return y.reshape(*lead, *y.shape[2:])

    def per_agent(self) -> list[tuple]:
        """(weight, bias) of each agent, unbound once (one backward node, not n)."""
        biases = [None] * self.weight.shape[0] if self.bias is None else self.bias.unbind(0)
        return list(zip(self.weight.unbind(0), biases, strict=True))

    def agent_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        return F.conv2d(x, weight, bias, self.stride, self.padding, self.dilation, self.groups)

    def reset_parameters(self) -> None:
        for i in range(self.weight.shape[0]):
            self.unstacked.reset_parameters(_view(self, i))

    def extra_repr(self) -> str:
        return f"n_agents={self.weight.shape[0]}, {super().extra_repr()}"


class _StackedConvs(nn.Sequential):
    """A Sequential of stacked convolutions and layers without parameters (activations,
    Flatten): on the CPU each agent's images go through all of them in turn, so every
    convolution reads one contiguous image batch; off it (or `grouped = True`) its layers
    run as they are, each convolution grouped over the agents. Input (b * n, C, H, W)."""

    unstacked = nn.Sequential
    grouped: bool | None = None  # None: grouped off the CPU

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _grouped(self, x):
            return super().forward(x)
        convs = {id(m): m.per_agent() for m in self if isinstance(m, _StackedConv2d)}
        n = len(next(iter(convs.values())))
        ys = []
        for i, xi in enumerate(x.reshape(-1, n, *x.shape[-3:]).unbind(1)):
            for m in self:
                xi = m.agent_forward(xi, *convs[id(m)][i]) if id(m) in convs else m(xi)
            ys.append(xi)
        y = torch.stack(ys, 1)  # (b, n, ...)
        return y.reshape(*x.shape[:-3], *y.shape[2:])

    @staticmethod
    def applies(module: nn.Module) -> bool:
        return (
            type(module) is nn.Sequential
            and any(type(m) is nn.Conv2d for m in module)
            and all(type(m) is nn.Conv2d or not [*m.parameters(), *m.buffers()] for m in module)
        )


def _grouped(module, x: torch.Tensor) -> bool:
    return module.grouped if module.grouped is not None else x.device.type != "cpu"


_STACKED = {nn.Linear: _StackedLinear, nn.Conv2d: _StackedConv2d}


def _batchable(module: nn.Module) -> bool:
    """Every layer with parameters or buffers has a stacked version."""
    for m in module.modules():
        own = [*m.parameters(recurse=False), *m.buffers(recurse=False)]
        if not own:
            continue
        if type(m) not in _STACKED or (isinstance(m, nn.Conv2d) and m.padding_mode != "zeros"):
            return False
    return True


def _stacked(modules: list[nn.Module], batched: bool) -> nn.Module:
    """A copy of modules[0] whose parameters and buffers are those of every module stacked
    along a new leading dim; `batched`: its Linear and Conv2d layers made stacked layers."""
    out = copy.deepcopy(modules[0])
    params, buffers = torch.func.stack_module_state(modules)
    for name, value in params.items():
        owner, _, leaf = name.rpartition(".")
        setattr(out.get_submodule(owner), leaf, nn.Parameter(value.detach().clone()))
    for name, value in buffers.items():
        owner, _, leaf = name.rpartition(".")
        out.get_submodule(owner).register_buffer(leaf, value.clone())
    if batched:
        for m in out.modules():
            if _StackedConvs.applies(m):
                m.__class__ = _StackedConvs
        for m in out.modules():
            if type(m) in _STACKED:
                m.__class__ = _STACKED[type(m)]
    return out


def _get(module: nn.Module, name: str) -> torch.Tensor:
    return reduce(getattr, name.split("."), module)


def _view(module: nn.Module, i: int) -> nn.Module:
    """A shallow copy of `module` with every parameter and buffer replaced by its slice [i]
    (stacked layers become the plain layer)."""
    view = copy.copy(module)
    if hasattr(type(module), "unstacked"):
        view.__class__ = type(module).unstacked
    view._parameters, view._buffers, view._modules = {}, {}, {}
    for name, value in (*module._parameters.items(), *module._buffers.items()):
        object.__setattr__(view, name, None if value is None else value[i])
    for name, child in module._modules.items():
        view._modules[name] = None if child is None else _view(child, i)
    return view


_PER_AGENT_KEY = re.compile(r"nets\.(\d+)\.(.+)")


def _from_per_agent_layout(module: PerAgent, state_dict, prefix: str, *_) -> None:
    """load_state_dict pre-hook: `nets.<i>.<name>` (one module per agent, before the
    networks were stacked) -> `stack.<name>` stacked over i, when every agent is there.
    Anything else is left for load_state_dict to report."""
    found: dict[str, dict[int, str]] = {}
    for key in list(state_dict):
        match = _PER_AGENT_KEY.fullmatch(key[len(prefix) :]) if key.startswith(prefix) else None
        if match:
            found.setdefault(match[2], {})[int(match[1])] = key
    for name, keys in found.items():
        if sorted(keys) != list(range(module.n_agents)) or prefix + "stack." + name in state_dict:
            continue
        state_dict[prefix + "stack." + name] = torch.stack([state_dict.pop(keys[i]) for i in range(module.n_agents)])


class MultiAgentNet(nn.Module):
    """Per-agent leaves -> (..., n_agents, n_out): `ObservationEncoder` then an MLP head.

    centralised: each agent's head reads its own features and every agent's (flattened),
    so a shared centralised critic still tells the agents apart.
    live_mask (centralised only): `forward` takes one more input after the leaves, the
    (..., n_agents) mask of the slots that hold an ego's observation; the other slots'
    features are zeroed in the everyone-view and the mask itself is read too, so the head
    can tell "ego gone" from an ego whose observation happens to be zeros.
    method: how per-agent networks (share_params=False) run, see `PerAgent`.
    """

    def __init__(
        self,
        leaves: list[Leaf],
        n_out: int,
        n_agents: int,
        *,
        share_params: bool,
        centralised: bool = False,
        live_mask: bool = False,
        hidden: int = 128,
        depth: int = 2,
        cnn_channels: int = 16,
        method: str = "auto",
    ):
        super().__init__()
        if live_mask and not centralised:
            raise ValueError("live_mask=True is for a centralised net (centralised=True)")
        self.n_agents, self.centralised, self.live_mask = n_agents, centralised, live_mask
        encoder = lambda: ObservationEncoder(leaves, hidden=hidden, depth=1, cnn_channels=cnn_channels)  # noqa: E731
        n_feat = encoder().n_features
        self.encoder = PerAgent(encoder, n_agents, share_params, [len(leaf.shape) for leaf in leaves], method)
        n_head = n_feat * (1 + n_agents) if centralised else n_feat
        n_head += n_agents if live_mask else 0
        self.head = PerAgent(
            lambda: mlp(n_head, n_out, hidden=hidden, depth=depth - 1), n_agents, share_params, [1], method
        )

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.live_mask:
            *inputs, mask = inputs
        feats = self.encoder(*inputs)  # (..., n, F)
        if self.centralised:
            shown = feats
            if self.live_mask:
                if mask.shape[-1] != self.n_agents:
                    raise ValueError(f"the live mask has shape {tuple(mask.shape)}; expected (..., {self.n_agents})")
                live = mask.to(feats.dtype).expand(feats.shape[:-1])  # (..., n)
                shown = feats * live.unsqueeze(-1)
            if self.head.share_params and isinstance(self.head.net[0], nn.Linear):
                return self._shared_centralised_head(feats, shown, live if self.live_mask else None)
            everyone = shown.flatten(-2).unsqueeze(-2).expand(*feats.shape[:-1], -1)  # (..., n, n*F)
            parts = [feats, everyone]
            if self.live_mask:
                parts.append(live.unsqueeze(-2).expand(*feats.shape[:-1], -1))  # (..., n, n)
            feats = torch.cat(parts, -1)
        return self.head(feats)

    def _shared_centralised_head(
        self, feats: torch.Tensor, shown: torch.Tensor, live: torch.Tensor | None
    ) -> torch.Tensor:
        """The shared head on [own features, everyone's, live mask], its first layer split by
        those blocks: the everyone and mask blocks are the same for every agent of a scene, so
        they are multiplied once per scene instead of once per agent (n times less work there,
        which grows with n^2 otherwise). The same function and parameters as the concatenation."""
        layers = self.head.net
        w, b = layers[0].weight, layers[0].bias  # read now: TorchRL's loss modules swap their own in
        f = feats.shape[-1]
        nf = f * self.n_agents
        h = feats @ w[:, :f].T + (shown.flatten(-2) @ w[:, f : f + nf].T).unsqueeze(-2)
        if live is not None:
            h = h + (live @ w[:, f + nf :].T).unsqueeze(-2)  # (..., n) mask -> (..., 1, H)
        if b is not None:
            h = h + b
        return layers[1:](h)

    def agent_state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """Agent i's weights in the layout of a shared network (`encoder.net.*`, `head.net.*`),
        e.g. for a one-vehicle `MultiAgentNet(..., 1, share_params=True)` (not centralised)."""
        return {
            f"{part}.net.{name}": value
            for part in ("encoder", "head")
            for name, value in getattr(self, part).agent_state_dict(i).items()
        }
