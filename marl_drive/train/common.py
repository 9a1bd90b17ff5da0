"""What the training scripts share: torch set-up, env factories, the model config. The
rest of their plumbing lives by concern (and is re-exported here for existing callers):
the run folder and loggers in `run`, checkpoints and resuming in `checkpoints`, batch
metrics in `metrics`, collection in `marl_drive.collectors`, evaluation in `marl_drive.eval`.
"""

from __future__ import annotations

import functools

import torch
from omegaconf import DictConfig, OmegaConf

from ..collectors import replay_buffer
from ..envs.torchrl_env import GROUP, make_torchrl_env
from ..eval import (
    CI_METHOD,
    METRICS,
    SOCIAL_COUNTS,
    baseline_policy,
    eval_policy,
    run_episodes,
    summarise,
    wilson_interval,
)
from ..models import ModelConfig
from .checkpoints import (
    batches,
    check_resume_matches,
    end_iteration,
    find_checkpoint,
    load_checkpoint,
    load_module_state,
    restore,
    save_checkpoint,
    start_or_resume,
)
from .config import ConfigError
from .metrics import count_batch, episode_metrics, episodes_ended
from .run import PACKAGES, Counters, Run, git_revision, package_versions, start_run

MASK = (GROUP, "mask")
__all__ = [
    "CI_METHOD",
    "METRICS",
    "MASK",
    "PACKAGES",
    "SOCIAL_COUNTS",
    "Counters",
    "Run",
    "baseline_policy",
    "batches",
    "check_resume_matches",
    "count_batch",
    "end_iteration",
    "env_factory",
    "episode_metrics",
    "episodes_ended",
    "eval_policy",
    "find_checkpoint",
    "git_revision",
    "load_checkpoint",
    "load_module_state",
    "model_config",
    "package_versions",
    "replay_buffer",
    "restore",
    "run_episodes",
    "save_checkpoint",
    "setup_torch",
    "spec_env",
    "start_or_resume",
    "start_run",
    "summarise",
    "wilson_interval",
    "worker_envs",
]


def anneal_lr(cfg: DictConfig, optim, counters) -> dict:
    """`algo.lr_anneal`: the learning rate falls linearly from `algo.lr` to 0 over the budget,
    set from the frames before this batch (a part with a rate of its own keeps it). Returns
    the rate to log, or nothing when the rate is fixed."""
    if not cfg.algo.lr_anneal:
        return {}
    optim.set_lr(cfg.algo.lr * max(1.0 - counters.frames / cfg.collector.total_frames, 0.0))
    return {"lr": optim.param_groups[0]["lr"]}


def setup_torch(cfg: DictConfig) -> None:
    """Seed torch; few threads (small networks: more threads cost more than they give)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)


def env_factory(cfg: DictConfig, worker: int = 0, seed_offset: int = 0, scenes: bool = True):
    """A picklable factory of the TorchRL env for worker `worker` (its own seed): batched
    over env.num_envs scenes when that is above 1 (`scenes=False`: one scene, for specs)."""
    seed = int(cfg.seed) + 1000 * worker + seed_offset
    if cfg.env.get("factory"):  # a user's PettingZoo env (marl_drive.envs.from_pettingzoo)
        from ..envs.pettingzoo_env import make_factory_env

        return functools.partial(
            make_factory_env,
            str(cfg.env.factory),
            seed=seed,
            device=cfg.device,
            kwargs=OmegaConf.to_container(cfg.env.factory_kwargs),
        )
    overrides = {**OmegaConf.to_container(cfg.scenario.params), **OmegaConf.to_container(cfg.env.overrides)}
    if scenes and cfg.env.get("num_envs", 1) > 1:
        overrides["num_envs"] = int(cfg.env.num_envs)
    return functools.partial(
        make_torchrl_env,
        cfg.scenario.name,
        n_agents=cfg.env.n_agents,
        action=cfg.env.action,
        observations=tuple(cfg.env.observations),
        seed=seed,
        device=cfg.device,
        **overrides,
    )


def spec_env(cfg: DictConfig):
    """An env to read specs from; it never resets, so it starts no SUMO. Every setting is
    validated here, before any simulation starts."""
    try:
        if cfg.env.get("num_envs", 1) > 1:  # every setting checked with the scenes (their networks are built here)
            env_factory(cfg)().close()
        env = env_factory(cfg, scenes=False)()
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"bad environment settings: {exc}") from None
    if env.n_agents != cfg.env.n_agents:  # a user's env.factory env brings its own agents
        env.close()
        raise ConfigError(
            f"env.n_agents={cfg.env.n_agents}, but env.factory={cfg.env.factory} makes an env of "
            f"{env.n_agents} agents: set env.n_agents={env.n_agents}"
        )
    return env


def model_config(cfg: DictConfig, centralised_critic: bool = False) -> ModelConfig:
    """The networks' settings (`marl_drive.models.ModelConfig`) from the config's `model`."""
    m = cfg.model
    return ModelConfig(
        share_params=m.share_params,
        centralised_critic=centralised_critic,
        hidden=m.hidden,
        depth=m.depth,
        cnn_channels=m.cnn_channels,
        init_action=None if m.get("init_action") is None else tuple(m.init_action),
        action_low=None if m.get("action_low") is None else tuple(m.action_low),
        action_high=None if m.get("action_high") is None else tuple(m.action_high),
    )


def worker_envs(cfg: DictConfig):
    """`env_factory` for `marl_drive.collectors.make_collector`: (worker, seed_offset) -> the
    worker's picklable env factory."""
    return functools.partial(env_factory, cfg)
