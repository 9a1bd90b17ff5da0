"""Evaluation: rollouts of checkpoints and baselines, and their statistics."""

from .rollouts import SOCIAL_COUNTS, baseline_policy, eval_policy, run_episodes
from .stats import CI_METHOD, METRICS, summarise, wilson_interval

__all__ = [
    "CI_METHOD",
    "METRICS",
    "SOCIAL_COUNTS",
    "baseline_policy",
    "eval_policy",
    "run_episodes",
    "summarise",
    "wilson_interval",
]
