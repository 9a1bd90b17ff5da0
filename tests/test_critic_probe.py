"""benchmarks/critic_probe.py on tiny DQN and discrete-SAC runs: it reads the critic along real
episodes, by outcome, and counts the replay buffer's collisions; a slim SAC checkpoint (no
critic) is refused with a message that says what it needs."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

from marl_drive.train import train_from_config
from test_train_algorithms import fast_config

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "critic_probe.py"


@pytest.fixture(scope="module")
def probe():
    spec = importlib.util.spec_from_file_location("critic_probe", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
