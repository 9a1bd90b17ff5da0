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
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule, ProbabilisticActor, QValueModule, TanhNormal

from .encoders import Leaf
from .multiagent import MultiAgentNet

GROUP = "agents"
OBS = (GROUP, "observation")
ACTION = (GROUP, "action")
# an actor with a box of its own (ModelConfig.action_low / action_high) draws here; the env gets
# the draw clamped to its box under ACTION, and the losses read this key
POLICY_ACTION = (GROUP, "policy_action")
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
    # Box actions: the actor's own box where it is wider than the env's (one bound per
    # dimension; None: the env's). Its draws are clamped to the env's box, so the part
    # outside acts as the bound. E.g. action_low=(0, -1, -1) for continuous actions: a
    # brake drawn in [-1, 0] is no brake, so the centre of the actor's box accelerates
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None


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


def actor_box(env, cfg: ModelConfig) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The actor's own (low, high) per action dimension when `cfg` widens the env's Box
    (`action_low` / `action_high`), else None. Raises ValueError for bounds that do not hold
    the env's box."""
    if cfg.action_low is None and cfg.action_high is None:
        return None
    spec = action_spec(env)
    if isinstance(spec, Categorical):
        raise ValueError("model.action_low / action_high widen a Box action space; lane actions have none")
    env_low, env_high = spec.space.low[0], spec.space.high[0]
    box = []
    for name, given, env_bound in (("action_low", cfg.action_low, env_low), ("action_high", cfg.action_high, env_high)):
        if given is None:
            box.append(env_bound.clone())
            continue
        values = torch.as_tensor([float(v) for v in given], dtype=env_bound.dtype)
        if values.shape != env_bound.shape or not torch.isfinite(values).all():
            raise ValueError(
                f"model.{name}={list(given)}: give {env_bound.numel()} finite values, one per action dimension"
            )
        box.append(values)
    low, high = box
    if (low > env_low).any() or (high < env_high).any():
        raise ValueError(
            f"model.action_low / action_high = {low.tolist()} / {high.tolist()}: the actor's box must hold "
            f"the env's, from {env_low.tolist()} to {env_high.tolist()}"
        )
    return low, high


class ToEnvBox(TensorDictModuleBase):
    """The draw of an actor with a wider box (POLICY_ACTION), clamped to the env's box (ACTION)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.in_keys, self.out_keys = [POLICY_ACTION], [ACTION]
        self.register_buffer("low", low.clone(), persistent=False)
        self.register_buffer("high", high.clone(), persistent=False)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        raw = td.get(POLICY_ACTION)
        td.set(ACTION, torch.minimum(torch.maximum(raw, self.low), self.high))
        return td


def actor_action_key(env, cfg: ModelConfig) -> tuple[str, str]:
    """Where the actor writes its draw, and the losses and Q(o, a) read it: POLICY_ACTION
    for an actor with a wider box, else ACTION."""
    return POLICY_ACTION if actor_box(env, cfg) is not None else ACTION


def env_policy(actor):
    """The actor as the env must be stepped with it: followed by its `ToEnvBox` where it has
    a box of its own, else the actor itself."""
    to_env = getattr(actor, "to_env_box", None)
    return actor if to_env is None else TensorDictSequential(actor, to_env)


def _net(env, cfg: ModelConfig, n_out: int, *, extra=(), centralised=False) -> tuple[MultiAgentNet, list]:
    keys, leaves = observation_inputs(env)
    for key, spec in extra:  # e.g. the action for a Q(s, a) network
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

    Writes ("agents", "action") and ("agents", "action_log_prob"); an actor with a box of its
    own (`cfg.action_low` / `action_high`) writes its draw to ("agents", "policy_action")
    instead, and `env_policy(actor)` clamps it to the env's box.
    """
    spec = action_spec(env)
    box = actor_box(env, cfg)  # lane actions with a box: refused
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
    low, high = box if box is not None else (spec.space.low[0], spec.space.high[0])
    net, keys = _net(env, cfg, 2 * n_act)
    if cfg.init_action is not None:
        _start_at(net, spec, cfg.init_action, low, high)
    module = TensorDictSequential(
        TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "params")]),
        TensorDictModule(
            NormalParamExtractor(), in_keys=[(GROUP, "params")], out_keys=[(GROUP, "loc"), (GROUP, "scale")]
        ),
    )
    actor = ProbabilisticActor(
        module,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[ACTION if box is None else POLICY_ACTION],
        spec=env.full_action_spec if box is None else Composite({POLICY_ACTION: _widened(spec, low, high)}),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
        log_prob_key=LOG_PROB,
    )
    if box is not None:  # not called by the actor itself: env_policy() appends it. Kept out of the
        # actor's modules, so that its state and the losses' copies of its parameters stay the actor's
        object.__setattr__(actor, "to_env_box", ToEnvBox(spec.space.low[0], spec.space.high[0]))
    return actor


def _widened(spec: Bounded, low: torch.Tensor, high: torch.Tensor) -> Bounded:
    """`spec` (the env's Box action spec) with the actor's box."""
    return Bounded(low=low.expand(spec.shape), high=high.expand(spec.shape), shape=spec.shape, dtype=spec.dtype)


def _start_at(net: MultiAgentNet, spec, action, box_low: torch.Tensor, box_high: torch.Tensor) -> None:
    """Shift the actor's pre-tanh mean so that its untrained most likely action is
    `action`: the last layer's bias of the loc outputs (every ego's, shared or not), within
    the actor's box (`box_low`, `box_high`). `action` must lie in the env's box. Values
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
    low, high = box_low.double(), box_high.double()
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
    `stochastic_actor`, an actor with a box of its own followed by its clamp to the env's
    box (`env_policy`), any other policy as it is."""
    if (
        isinstance(actor, ProbabilisticActor)
        and actor.module[-1].distribution_class is D.Categorical
        and isinstance(actor.module[0], TensorDictModule)
        and len(actor.module) == 2
    ):
        return CategoricalSampler(actor)
    return env_policy(actor)


def state_value_critic(env, cfg: ModelConfig) -> TensorDictModule:
    """V(o) per ego -> ("agents", "state_value"); centralised (MAPPO) when cfg says so."""
    net, keys = _net(env, cfg, 1, centralised=cfg.centralised_critic)
    return TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "state_value")])


def q_network(env, cfg: ModelConfig) -> TensorDictModule:
    """Lane actions: Q(o, .) -> ("agents", "action_value"). Continuous: Q(o, a) ->
    ("agents", "state_action_value"), `a` the actor's draw (in the actor's box where it has
    one of its own: `actor_action_key`)."""
    spec = action_spec(env)
    if isinstance(spec, Categorical):
        net, keys = _net(env, cfg, spec.space.n, centralised=cfg.centralised_critic)
        return TensorDictModule(net, in_keys=keys, out_keys=[(GROUP, "action_value")])
    box = actor_box(env, cfg)
    action = (ACTION, spec) if box is None else (POLICY_ACTION, _widened(spec, *box))
    net, keys = _net(env, cfg, 1, extra=[action], centralised=cfg.centralised_critic)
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
