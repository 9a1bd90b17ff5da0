"""Actors and critics for the `agents` group, built from an env's specs.

Every builder returns TensorDict modules with declared in/out keys:
  observation leaves ("agents", "observation", ...)  ->  ("agents", <out>)
Observation kinds are never named here: the leaves come from the env's observation spec,
so image kinds get a CNN and vector kinds an MLP wherever they appear.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import distributions as D
from torchrl.data import Bounded, Categorical
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule, ProbabilisticActor, QValueModule, TanhNormal

from .encoders import Leaf
from .multiagent import MultiAgentNet

GROUP = "agents"
OBS = (GROUP, "observation")
ACTION = (GROUP, "action")
LOG_PROB = (GROUP, "action_log_prob")
OBSERVED = (GROUP, "observed")  # (*B, N) bool: the slot holds an ego's observation (also its final one)


@dataclass
class ModelConfig:
    """Network settings shared by every algorithm."""

    share_params: bool = True  # one network for every ego (True) or one per ego
    centralised_critic: bool = False  # MAPPO: the critic sees every live ego's observation
    hidden: int = 128
    depth: int = 2
    cnn_channels: int = 16
    # Box actions: the actor's most likely action at the start (one value per action
    # dimension, in the action's units), set through its last layer's bias; None: the centre
    # of the box. Drawn actions spread around it, nearer the centre on average
    init_action: tuple[float, ...] | None = None


def observation_inputs(env) -> tuple[list[tuple], list[Leaf]]:
    """The observation leaves of one agent: their keys in the TensorDict and their shapes."""
    spec = env.full_observation_spec[OBS]
    keys, leaves = [], []
    for key in sorted(spec.keys(include_nested=True, leaves_only=True), key=str):
        keys.append(OBS + (key if isinstance(key, tuple) else (key,)))
        leaves.append(_leaf(spec[key]))
    return keys, leaves


def _leaf(spec) -> Leaf:
    high = float(spec.space.high.max()) if isinstance(spec, Bounded) else 1.0
    return Leaf(tuple(spec.shape[1:]), spec.dtype, high if high > 0 else 1.0)


def action_spec(env):
    return env.full_action_spec[ACTION]


def is_discrete(env) -> bool:
    return isinstance(action_spec(env), Categorical)


def _net(env, cfg: ModelConfig, n_out: int, *, extra_keys=(), centralised=False) -> tuple[MultiAgentNet, list]:
    keys, leaves = observation_inputs(env)
    for key in extra_keys:  # e.g. the action for a Q(s, a) network
        spec = env.full_action_spec[key] if key in env.full_action_spec.keys(True) else env.full_observation_spec[key]
        keys.append(key)
        leaves.append(_leaf(spec))
    if centralised:  # which slots hold an observation: a finished ego's zeroed slot is not read as one
        if OBSERVED not in env.full_observation_spec.keys(True):
            raise ValueError(
                f"a centralised critic reads {OBSERVED}, the (*B, N) bool of the slots that hold an "
                "observation, and this env has none: add it to the env's observation spec and output "
                "(marl_drive's TorchRL views and from_pettingzoo write it)"
            )
        keys.append(OBSERVED)
    net = MultiAgentNet(
        leaves,
        n_out,
        env.n_agents,
        share_params=cfg.share_params,
        centralised=centralised,
        live_mask=centralised,
        hidden=cfg.hidden,
        depth=cfg.depth,
        cnn_channels=cfg.cnn_channels,
    )
    return net, keys


def stochastic_actor(env, cfg: ModelConfig) -> ProbabilisticActor:
    """pi(a | o) per ego: Categorical over lane actions, or TanhNormal within the Box bounds.

    Writes ("agents", "action") and ("agents", "action_log_prob").
    """
    spec = action_spec(env)
    if isinstance(spec, Categorical):
        net, keys = _net(env, cfg, spec.space.n)
        module = TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "logits")])
        return ProbabilisticActor(
            module,
            in_keys={"logits": (GROUP, "logits")},
            out_keys=[ACTION],
            spec=env.full_action_spec,
            distribution_class=D.Categorical,
            return_log_prob=True,
            log_prob_key=LOG_PROB,
        )
    n_act = spec.shape[-1]
    net, keys = _net(env, cfg, 2 * n_act)
    if cfg.init_action is not None:
        _start_at(net, spec, cfg.init_action)
    module = TensorDictSequential(
        TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "params")]),
        TensorDictModule(
            NormalParamExtractor(), in_keys=[(GROUP, "params")], out_keys=[(GROUP, "loc"), (GROUP, "scale")]
        ),
    )
    return ProbabilisticActor(
        module,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[ACTION],
        spec=env.full_action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low[0], "high": spec.space.high[0]},
        return_log_prob=True,
        log_prob_key=LOG_PROB,
    )


def _start_at(net: MultiAgentNet, spec, action) -> None:
    """Shift the actor's pre-tanh mean so that its untrained most likely action is
    `action`: the last layer's bias of the loc outputs (every ego's, shared or not). Values
    within 2.5 % of the box's width of a bound are taken that far inside it (tanh reaches a
    bound only at infinity)."""
    low, high = spec.space.low[0].double(), spec.space.high[0].double()
    n_act = low.numel()
    values = torch.as_tensor([float(v) for v in action], dtype=torch.float64)
    if values.shape != (n_act,) or not torch.isfinite(values).all():
        raise ValueError(f"model.init_action={list(action)}: give {n_act} finite values, one per action dimension")
    if ((values < low) | (values > high)).any():
        raise ValueError(
            f"model.init_action={list(action)}: outside the action box, from {low.tolist()} to {high.tolist()}"
        )
    margin = 0.025 * (high - low)
    inside = torch.minimum(torch.maximum(values, low + margin), high - margin)
    loc = torch.atanh(2 * (inside - low) / (high - low) - 1)
    name, bias = list(net.head.named_parameters())[-1]
    if not name.endswith("bias") or bias.shape[-1] != 2 * n_act:
        raise RuntimeError(f"the actor's last parameter is {name} of shape {tuple(bias.shape)}, not its output bias")
    with torch.no_grad():
        bias[..., :n_act] = loc.to(bias.dtype)


class CategoricalSampler(TensorDictModuleBase):
    """The Categorical `stochastic_actor` as a collector calls it, in one forward: the same
    network (its parameters, not a copy), logits -> action and its log-probability, written
    to the same keys. Under `ExplorationType.RANDOM` (what collectors set) it draws the action
    as `torch.distributions.Categorical` does, the same draw for the same RNG state; otherwise
    the most likely action (the actor's default, deterministic). It skips the distribution
    object and TensorDict bookkeeping that the loss needs and a step does not: a collection
    step of 4 egos costs about half the actor's call."""

    def __init__(self, actor: ProbabilisticActor):
        super().__init__()
        module = actor.module[0]
        self.net = module.module
        self.in_keys = list(module.in_keys)
        self.out_keys = [(GROUP, "logits"), ACTION, LOG_PROB]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        logits = self.net(*(td.get(k) for k in self.in_keys))
        log_p = logits - logits.logsumexp(-1, keepdim=True)  # as Categorical normalises them
        if exploration_type() == ExplorationType.RANDOM:
            n = logits.shape[-1]
            probs = torch.softmax(logits, -1).reshape(-1, n)
            action = torch.multinomial(probs, 1, True).reshape(logits.shape[:-1])
        else:
            action = logits.argmax(-1)
        td.set(self.out_keys[0], logits)
        td.set(ACTION, action)
        td.set(LOG_PROB, log_p.gather(-1, action.unsqueeze(-1)).squeeze(-1))
        return td


def collection_policy(actor):
    """What a collector should step the env with: `CategoricalSampler` for a Categorical
    `stochastic_actor`, any other policy as it is."""
    if (
        isinstance(actor, ProbabilisticActor)
        and actor.module[-1].distribution_class is D.Categorical
        and isinstance(actor.module[0], TensorDictModule)
        and len(actor.module) == 2
    ):
        return CategoricalSampler(actor)
    return actor


def state_value_critic(env, cfg: ModelConfig) -> TensorDictModule:
    """V(o) per ego -> ("agents", "state_value"); centralised (MAPPO) when cfg says so."""
    net, keys = _net(env, cfg, 1, centralised=cfg.centralised_critic)
    return TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "state_value")])


def q_network(env, cfg: ModelConfig) -> TensorDictModule:
    """Lane actions: Q(o, .) -> ("agents", "action_value"). Continuous: Q(o, a) ->
    ("agents", "state_action_value")."""
    spec = action_spec(env)
    if isinstance(spec, Categorical):
        net, keys = _net(env, cfg, spec.space.n, centralised=cfg.centralised_critic)
        return TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "action_value")])
    net, keys = _net(env, cfg, 1, extra_keys=[ACTION], centralised=cfg.centralised_critic)
    return TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "state_action_value")])


def greedy_q_policy(env, qnet: TensorDictModule) -> TensorDictSequential:
    """Q network + argmax: writes ("agents", "action") and ("agents", "chosen_action_value")."""
    return TensorDictSequential(
        qnet,
        QValueModule(
            action_value_key=(GROUP, "action_value"),
            out_keys=[ACTION, (GROUP, "action_value"), (GROUP, "chosen_action_value")],
            action_space="categorical",
        ),
    )


def epsilon_greedy(env, policy, *, eps_init: float, eps_end: float, annealing_frames: int) -> TensorDictSequential:
    """Exploration for collection; call `.step(frames)` on the EGreedyModule (the last module)."""
    return TensorDictSequential(
        policy,
        EGreedyModule(
            env.full_action_spec,
            eps_init=eps_init,
            eps_end=eps_end,
            annealing_num_steps=annealing_frames,
            action_key=ACTION,
        ),
    )
