"""Losses for the `agents` group (masked), and composition of custom loss terms."""

from .builders import dqn_loss, ppo_loss, sac_loss, target_updater
from .composition import ComposedLoss, LossNetwork, Term, TermConfig, resolve_target, terms_from_config
from .examples import keep_lane_bc
from .nstep import n_step_returns, use_n_step

__all__ = [
    "ComposedLoss",
    "LossNetwork",
    "Term",
    "TermConfig",
    "dqn_loss",
    "keep_lane_bc",
    "n_step_returns",
    "ppo_loss",
    "resolve_target",
    "sac_loss",
    "target_updater",
    "terms_from_config",
    "use_n_step",
]
