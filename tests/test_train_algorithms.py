"""Every training script runs on real SUMO with tiny batches: each algorithm x shared /
per-ego networks x 1 / 3 egos does two iterations and its parameters move."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from marl_drive.train import compose, train_from_config

FAST = [
    "scenario=merge",
    "scenario.params.episode_steps=100",
    "model=small",
    "logger=csv",
    "collector.frames_per_batch=16",
    "collector.total_frames=32",
    "checkpoint_every=1",
    "collector.isolate=false",
]  # collect in the test's process: no worker start-up per test
ALGO_FAST = {
    "dqn": ["algo.warmup_frames=0", "algo.buffer_size=64", "algo.batch_size=8", "algo.updates_per_batch=2"],
    "ppo": ["algo.minibatch_size=8", "algo.epochs=2"],
    "sac": [
        "algo.warmup_frames=0",
        "algo.buffer_size=64",
        "algo.batch_size=8",
        "algo.updates_per_batch=2",
        "env.action=continuous",
    ],
}


def fast_config(tmp_path: Path, algo: str, *extra: str):
    return compose(
        [
            f"algo={algo}",
            *FAST,
            *ALGO_FAST["sac" if algo == "sac" else algo.replace("mappo", "ppo")],
            f"run_dir={tmp_path / 'run'}",
            *extra,
        ]
    )


def network_params(checkpoint: Path) -> dict:
    state = torch.load(checkpoint, weights_only=False)
    return {f"{net}.{k}": v for net, sd in state["networks"].items() for k, v in sd.items()}


def assert_parameters_moved(run_dir: Path) -> None:
    first, second = (network_params(run_dir / "checkpoints" / f"iter_{i:06d}.pt") for i in (1, 2))
    assert first.keys() == second.keys()
    moved = [k for k in first if not torch.equal(first[k], second[k])]
    assert moved, "no parameter changed between iterations 1 and 2"


@pytest.mark.parametrize("n_agents", [1, 3])
@pytest.mark.parametrize("share", [True, False])
@pytest.mark.parametrize("algo", ["dqn", "ppo", "sac"])
def test_two_iterations_move_the_parameters(tmp_path, algo, share, n_agents):
    cfg = fast_config(tmp_path, algo, f"env.n_agents={n_agents}", f"model.share_params={share}")
    result = train_from_config(cfg)
    assert result["counters"].frames == 32 and result["counters"].iterations == 2
    assert result["counters"].updates > 0
    assert_parameters_moved(Path(result["run_dir"]))


@pytest.mark.parametrize(
    "algo, extra",
    [
        ("mappo", ["env.n_agents=3"]),  # centralised critic
        ("mappo", ["env.n_agents=3", "model.share_params=false"]),  # per-ego centralised heads, stacked
        ("sac", ["env.n_agents=3", "algo.centralised_critic=true"]),  # centralised twin Q, vmapped
        ("sac", ["env.n_agents=3", "algo.centralised_critic=true", "model.share_params=false"]),
        ("ppo", ["env.action=continuous", "env.n_agents=2"]),
        ("sac", ["env.action=lane", "env.n_agents=2"]),  # discrete SAC
        (
            "ppo",
            [
                "env.n_agents=2",
                "loss.extra_terms=[{target: marl_drive.losses.examples.keep_lane_bc, weight: 0.1}]",
                "loss.weights={loss_entropy: 2.0}",
            ],
        ),
    ],
)
def test_variants_train(tmp_path, algo, extra):
    result = train_from_config(fast_config(tmp_path, algo, *extra))
    assert result["counters"].iterations == 2
    assert_parameters_moved(Path(result["run_dir"]))
    if any("extra_terms" in e for e in extra):
        assert "loss_keep_lane_bc" in result


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_an_actor_with_a_box_of_its_own_trains_on_its_draws(tmp_path, algo):
    """model.action_low=[0,-1,-1]: PPO and SAC train on the actor's draws (brakes in
    [-1, 1]); SAC's replay holds them, from the warm-up on (the untrained actor's draws, not
    the env's random actions), beside the clamped actions the env was given."""
    extra = ["env.n_agents=2", "model.action_low=[0,-1,-1]", "env.action=continuous"]
    if algo == "sac":
        extra.append("algo.warmup_frames=16")
    cfg = fast_config(tmp_path, algo, *extra)
    from marl_drive.models.policies import POLICY_ACTION
    from marl_drive.train import ppo, sac

    base = (ppo if algo == "ppo" else sac).networks_and_loss(cfg)[1]
    assert base.tensor_keys.action == POLICY_ACTION  # the loss reads the actor's draws, not the clamped action
    result = train_from_config(cfg)
    assert result["counters"].iterations == 2
    assert_parameters_moved(Path(result["run_dir"]))
    if algo == "sac":
        state = torch.load(tmp_path / "run" / "checkpoints" / "iter_000002.pt", weights_only=False)
        stored = state["buffer"]["_storage"]["_storage"]
        draws, actions = stored["agents.policy_action"][:32], stored["agents.action"][:32]
        assert (draws[:16, :, 1] < 0).any() and (draws[16:, :, 1] < 0).any(), "brakes drawn below the env's bound"
        torch.testing.assert_close(actions[..., 1], draws[..., 1].clamp_min(0.0))
        torch.testing.assert_close(actions[..., [0, 2]], draws[..., [0, 2]])
