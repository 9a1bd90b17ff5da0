"""benchmarks/sb3_compare.py at a tiny budget: every setup (marl_drive in the learner and with an
asynchronous worker, SB3 on sb3_vec_env, SB3 through SuperSuit) trains, is evaluated and gives
a row.

Skipped unless stable_baselines3 and supersuit are installed (they are not marl_drive
dependencies; see the header of benchmarks/sb3_compare.py for the install).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from conftest import benchmark_script

pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")


@pytest.fixture(scope="module")
def sb3_compare():
    return benchmark_script("sb3_compare")


def test_vectorised_env_is_the_flattened_pettingzoo_env(sb3_compare):
    args = sb3_compare.parse_args(["--agents", "2", "--frames", "100", "--env", "episode_steps=30"])
    cfg = sb3_compare.make_config(args)
    venv, original = sb3_compare.make_sb3_vec_env(cfg)
    original.close()
    try:
        assert venv.num_envs == 2  # one slot per ego
        obs = venv.reset()
        space = original.unwrapped.dict_space
        assert obs.shape == (2, gymnasium.spaces.flatdim(space)) and obs.dtype == np.float32
        episode_ends = 0
        for _ in range(80):  # past the end of the first episode: the vec env resets by itself
            obs, rewards, dones, infos = venv.step(np.zeros(2, dtype=np.int64))
            assert np.isfinite(obs).all() and rewards.shape == (2,)
            if dones.any():
                assert dones.all()  # black death: every slot ends together
                episode_ends += 1
        assert episode_ends >= 2
    finally:
        venv.close()


def test_native_vec_env_sees_the_same_env_as_the_supersuit_route(sb3_compare):
    args = sb3_compare.parse_args(["--agents", "2", "--frames", "100", "--env", "episode_steps=30"])
    cfg = sb3_compare.make_config(args)
    venv, original = sb3_compare.make_sb3_vec_env(cfg)
    original.close()
    try:
        first = venv.reset()
    finally:
        venv.close()
    native = sb3_compare.make_native_vec_env(cfg)
    try:
        assert native.num_envs == 2 and not native.respawn  # marl_drive's default episodes
        np.testing.assert_array_equal(native.reset(), first)  # same seed, same flat layout
    finally:
        native.close()
    scenes = sb3_compare.make_native_vec_env(
        sb3_compare.make_config(sb3_compare.parse_args(["--agents", "2", "--frames", "100", "--num-envs", "2"]))
    )
    try:
        assert scenes.num_envs == 4  # the config's scenes x egos
    finally:
        scenes.close()


def test_tiny_comparison_gives_every_row(sb3_compare, tmp_path):
    args = sb3_compare.parse_args(
        [
            "--agents",
            "2",
            "--frames",
            "120",
            "--frames-per-batch",
            "60",
            "--minibatch",
            "30",
            "--episodes",
            "1",
            "--env",
            "episode_steps=60",
        ]
    )
    report = sb3_compare.compare(args, isolate=False)
    rows = {r["setup"]: r for r in report["results"]}
    assert (
        set(rows)
        == set(sb3_compare.SETUPS)
        == {"marl_drive", "marl_drive_prefetch", "marl_drive_async", "sb3", "sb3_supersuit"}
    )
    assert report["budget"] == {"env_steps": 120, "agent_steps": 240}
    for r in rows.values():
        assert r["env_steps"] == 120 and r["agent_steps"] == 240  # the same agent-step budget
        assert r["agent_steps_per_s"] > 0 and r["eval_episodes"] == 1
        for key in ("success", "collision", "off_road"):
            assert 0.0 <= r[key] <= 1.0
        assert np.isfinite(r["return"])
    for setup in ("marl_drive_prefetch", "marl_drive_async", "sb3", "sb3_supersuit"):
        assert rows[setup]["episode_seeds"] == rows["marl_drive"]["episode_seeds"]  # the same evaluation
    text = sb3_compare.table(report)
    assert all(setup in text for setup in rows)


def test_network_and_hyperparameters_follow_the_marl_drive_config(sb3_compare):
    args = sb3_compare.parse_args(["--agents", "4", "--frames", "1000"])
    cfg = sb3_compare.make_config(args)
    hp = sb3_compare.sb3_hyperparameters(cfg)
    h, d = int(cfg.model.hidden), int(cfg.model.depth)
    assert hp["policy_kwargs"]["net_arch"] == {"pi": [h] * d, "vf": [h] * d}
    assert hp["n_steps"] == cfg.collector.frames_per_batch
    assert hp["batch_size"] == cfg.algo.minibatch_size * 4
    assert sb3_compare.sb3_hyperparameters(cfg, scenes=4)["n_steps"] == cfg.collector.frames_per_batch // 4
    assert (hp["gamma"], hp["gae_lambda"], hp["clip_range"], hp["ent_coef"], hp["n_epochs"], hp["learning_rate"]) == (
        cfg.algo.gamma,
        cfg.algo.lmbda,
        cfg.algo.clip_epsilon,
        cfg.algo.entropy_coeff,
        cfg.algo.epochs,
        cfg.algo.lr,
    )
