"""Training: one readable script per algorithm (dqn, ppo, sac), Hydra configs with schemas.

from marl_drive.train import compose, train_from_config
cfg = compose(["algo=ppo", "scenario=merge", "env.n_agents=4"])
result = train_from_config(cfg)
"""

from .cli import evaluate, train, train_from_config
from .config import ConfigError, compose

__all__ = ["ConfigError", "compose", "evaluate", "train", "train_from_config"]
