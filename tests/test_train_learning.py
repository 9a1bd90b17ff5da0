"""PPO with shared parameters learns: after ~1 minute of training on the loop its greedy
policy's mean return clearly beats the random policy's on the same episodes (fixed seeds)."""

from __future__ import annotations

import pytest
import torch

from marl_drive.train import common, compose, train_from_config
from marl_drive.train.cli import EvalConfig, evaluate_checkpoint

EPISODES = 4
SCENARIO = ["scenario=loop", "scenario.params.episode_steps=200", "env.n_agents=2"]


def random_policy_return(cfg, seed: int) -> float:
    torch.manual_seed(seed)
    env = common.spec_env(cfg)
    try:
        results, _ = common.run_episodes(env, lambda td: td.update(env.full_action_spec.rand()), EPISODES, seed=seed)
    finally:
        env.close()
    return common.summarise(results)["overall"]["return"]


@pytest.mark.slow
def test_ppo_shared_beats_random(tmp_path):
    cfg = compose(
        [
            "algo=ppo",
            *SCENARIO,
            "model=small",
            "model.share_params=true",
            "collector.total_frames=10000",
            "collector.frames_per_batch=1000",
            "algo.minibatch_size=250",
            "algo.epochs=4",
            "algo.lr=1e-3",
            "logger=csv",
            f"run_dir={tmp_path / 'run'}",
            "seed=0",
            "checkpoint_every=100",
        ]
    )
    train_from_config(cfg)
    eval_seed = 12345
    trained = evaluate_checkpoint(
        EvalConfig(checkpoint=str(tmp_path / "run"), episodes=EPISODES, seed=eval_seed, video=False)
    )["overall"]["return"]
    random = random_policy_return(cfg, eval_seed)
    print(f"PPO (shared, 10k frames) mean return {trained:.1f} vs random {random:.1f}")
    assert trained > random + max(50.0, 0.25 * abs(random)), (trained, random)
