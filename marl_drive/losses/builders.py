"""TorchRL losses keyed to the `agents` group, with finished egos masked out.

Each builder returns the LossModule ready to call on a batch of transitions: keys set to
the group's entries, `loss_mask_key = ("agents", "mask")` (the root mask of a transition
says which egos were live during that step), and its value estimator made.
"""

from __future__ import annotations

from torchrl.data import Categorical
from torchrl.objectives import ClipPPOLoss, DiscreteSACLoss, DQNLoss, HardUpdate, SACLoss, SoftUpdate, ValueEstimators

GROUP = "agents"
MASK = (GROUP, "mask")
ACTION = (GROUP, "action")
_ENV_KEYS = dict(reward=(GROUP, "reward"), done=(GROUP, "done"), terminated=(GROUP, "terminated"))


def dqn_loss(
    q_policy, action_spec, *, gamma: float = 0.99, double_dqn: bool = True, loss_function: str = "l2"
) -> DQNLoss:
    """Double DQN on lane actions; `q_policy` writes ("agents", "action_value"/"chosen_action_value").
    Pair it with `target_updater(loss, "hard", interval=N)`."""
    if not isinstance(action_spec, Categorical):
        raise ValueError(
            f"DQN needs discrete (lane) actions, got the action spec {type(action_spec).__name__}; "
            "use env.action=lane, or PPO/SAC for continuous actions"
        )
    loss = DQNLoss(
        q_policy, delay_value=True, double_dqn=double_dqn, action_space=action_spec, loss_function=loss_function
    )
    loss.set_keys(
        action_value=(GROUP, "action_value"),
        value=(GROUP, "chosen_action_value"),
        action=(GROUP, "action"),
        **_ENV_KEYS,
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    loss.loss_mask_key = MASK
    return loss


def ppo_loss(
    actor,
    critic,
    *,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    clip_epsilon: float = 0.2,
    entropy_coeff: float = 0.01,
    critic_coeff: float = 1.0,
    loss_critic_type: str = "smooth_l1",
    action_key=ACTION,
) -> ClipPPOLoss:
    """Clipped PPO with GAE (IPPO; MAPPO when the critic is centralised). Advantages land in
    ("agents", "advantage"), value targets in ("agents", "value_target"). `action_key`: where
    the actor writes its draw (`marl_drive.models.actor_action_key`)."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=clip_epsilon,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff,
        critic_coeff=critic_coeff,
        loss_critic_type=loss_critic_type,
        normalize_advantage=False,
    )
    loss.set_keys(
        advantage=(GROUP, "advantage"),
        value_target=(GROUP, "value_target"),
        value=(GROUP, "state_value"),
        sample_log_prob=(GROUP, "action_log_prob"),
        action=action_key,
        **_ENV_KEYS,
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
    loss.loss_mask_key = MASK
    return loss


def sac_loss(
    actor,
    qnet,
    action_spec,
    *,
    gamma: float = 0.99,
    alpha_init: float = 1.0,
    num_qvalue_nets: int = 2,
    target_entropy: float | None = None,
    action_key=ACTION,
):
    """SAC (continuous actions, Q(o, a)) or discrete SAC (lane actions, Q(o, .)), twin Q,
    learned alpha; pair it with `target_updater(loss, "soft", tau=...)`. `target_entropy`
    (nats) is what the temperature holds the policy's entropy at; None: -(action dims) for
    continuous actions, TorchRL's 0.98 ln(n) for n discrete ones. `action_key`: where the
    actor writes its draw and Q(o, a) reads it (`marl_drive.models.actor_action_key`)."""
    common = dict(num_qvalue_nets=num_qvalue_nets, alpha_init=alpha_init, delay_qvalue=True)
    if target_entropy is not None:
        common["target_entropy"] = float(target_entropy)
    if isinstance(action_spec, Categorical):
        loss = DiscreteSACLoss(actor, qnet, action_space=action_spec, num_actions=action_spec.space.n, **common)
        loss.set_keys(
            action_value=(GROUP, "action_value"),
            action=(GROUP, "action"),
            log_prob=(GROUP, "action_log_prob"),
            **_ENV_KEYS,
        )
    else:
        common.setdefault("target_entropy", -float(action_spec.shape[-1]))
        loss = SACLoss(actor, qnet, action_spec=action_spec, **common)
        loss.set_keys(
            state_action_value=(GROUP, "state_action_value"),
            action=action_key,
            log_prob=(GROUP, "action_log_prob"),
            **_ENV_KEYS,
        )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    loss.loss_mask_key = MASK
    return loss


def target_updater(loss, kind: str, *, interval: int = 100, tau: float = 0.005):
    """HardUpdate every `interval` calls of `.step()`, or SoftUpdate with `tau`."""
    if kind == "hard":
        return HardUpdate(loss, value_network_update_interval=interval)
    if kind == "soft":
        return SoftUpdate(loss, tau=tau)
    raise ValueError(f"target update kind {kind!r}: use 'hard' or 'soft'")
