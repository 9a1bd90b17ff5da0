"""benchmarks/critic_probe.py on tiny DQN and discrete-SAC runs: it reads the critic along real
episodes, by outcome, and counts the replay buffer's collisions; a slim SAC checkpoint (no
critic) is refused with a message that says what it needs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import benchmark_script
from marl_drive.train import train_from_config
from test_train_algorithms import fast_config


@pytest.fixture(scope="module")
def probe():
    return benchmark_script("critic_probe")


@pytest.mark.parametrize("algo", ["dqn", "sac"])
def test_the_probe_reads_the_critic_along_every_ego_episode(tmp_path, probe, algo, capsys):
    run = Path(train_from_config(fast_config(tmp_path, algo, "env.n_agents=2", "env.action=lane"))["run_dir"])
    out = tmp_path / "probe.json"
    assert probe.main([str(run), "--episodes", "2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["algo"] == algo and report["episodes"] == 2
    assert sum(row["ego_episodes"] for row in report["by_outcome"].values()) == 2 * 2
    for row in report["by_outcome"].values():
        assert math.isfinite(row["mean_q_taken"]) and math.isfinite(row["mean_return"])
    assert (report["alpha"] is None) == (algo == "dqn")
    buffer = report["replay_buffer"]
    assert buffer is not None and 0 <= buffer["collisions"] <= buffer["live_transitions"] > 0
    assert "mean Q(o,a)" in capsys.readouterr().out


def test_a_slim_sac_checkpoint_is_refused(tmp_path, probe):
    run = Path(train_from_config(fast_config(tmp_path, "sac", "env.action=lane"))["run_dir"])
    state = torch.load(run / "checkpoints" / "iter_000002.pt", weights_only=False)
    slim = tmp_path / "slim.pt"
    torch.save({k: v for k, v in state.items() if k not in ("loss", "optim", "buffer")}, slim)
    with pytest.raises(SystemExit, match="a full SAC one"):
        probe.main([str(slim), "--episodes", "1", "--out", str(tmp_path / "x.json")])


def test_the_analysis_sets_the_value_taken_beside_the_discounted_return_from_each_step(probe):
    """Rewards 1, 1, -100 at gamma 0.9 give returns -79.1, -89, -100 from each step; the
    steps before the collision count back from the last."""
    crash = {
        "outcome": "collision",
        "steps": [(np.array([0.0, 1.0]), 1, 1.0), (np.array([2.0, 3.0]), 0, 1.0), (np.array([4.0, 6.0]), 1, -100.0)],
    }
    goal = {"outcome": "goal", "steps": [(np.array([7.0, 8.0]), 0, 2.0)]}
    out = probe.analyse([crash, goal], gamma=0.9)
    assert out["by_outcome"]["collision"] == {
        "ego_episodes": 1,
        "mean_q_taken": pytest.approx((1.0 + 2.0 + 6.0) / 3),
        "mean_return": pytest.approx((-79.1 - 89.0 - 100.0) / 3),
    }
    assert out["by_outcome"]["goal"]["mean_q_taken"] == 7.0 and out["by_outcome"]["goal"]["mean_return"] == 2.0
    assert out["before_collision"][1] == {
        "ego_episodes": 1,
        "mean_q_taken": 6.0,
        "mean_return": pytest.approx(-100.0),
        "q_spread_over_actions": 2.0,
    }
    assert out["before_collision"][2]["mean_q_taken"] == 2.0
    assert out["before_collision"][2]["mean_return"] == pytest.approx(-89.0)
    assert 5 not in out["before_collision"]  # the ego drove only 3 steps
