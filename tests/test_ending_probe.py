"""benchmarks/ending_probe.py on a tiny continuous PPO run and a lane DQN run: one row per
ego-episode with how it ended and how it drove before, grouped by ending."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import benchmark_script
from marl_drive.train import train_from_config
from test_train_algorithms import fast_config


@pytest.fixture(scope="module")
def probe():
    return benchmark_script("ending_probe")


@pytest.mark.parametrize(("algo", "action"), [("ppo", "continuous"), ("dqn", "lane")])
def test_the_probe_reports_every_ego_episode_by_its_ending(tmp_path, probe, algo, action, capsys):
    run = Path(train_from_config(fast_config(tmp_path, algo, "env.n_agents=2", f"env.action={action}"))["run_dir"])
    out = tmp_path / "ending.json"
    assert probe.main([str(run), "--episodes", "2", "--window", "5", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = report["ego_episodes"]
    assert report["action"] == action and len(rows) == 2 * 2
    assert {r["agent"] for r in rows} == {"ego_0", "ego_1"}
    assert sum(s["ego_episodes"] for s in report["by_ending"].values()) == 4
    for r in rows:
        assert r["ending"] in (*probe.ENDINGS, "none") and 1 <= r["step"] <= 100
        assert r["speed"] >= 0.0
        if action == "continuous":
            assert 0.0 <= r["throttle"] <= 1.0 and 0.0 <= r["brake"] <= 1.0
        else:  # SUMO keeps lane egos at or below the limit, and they never steer
            assert r["throttle"] is None and r["steering_swing"] == 0.0
            assert r["max_over_limit"] is None or r["max_over_limit"] <= 1e-3
    assert "max_over_limit" in capsys.readouterr().out
    if action == "continuous":  # drawn actions: the same episodes, other actions
        assert probe.main([str(run), "--episodes", "2", "--window", "5", "--draw", "--out", str(out)]) == 0
        drawn = json.loads(out.read_text())
        assert drawn["draw"] is True and len(drawn["ego_episodes"]) == 4
        assert [r["throttle"] for r in drawn["ego_episodes"]] != [r["throttle"] for r in rows]


def test_bad_arguments_are_refused(probe, capsys):
    with pytest.raises(SystemExit):
        probe.main(["no-such-checkpoint", "--window", "1"])
    assert "--window" in capsys.readouterr().err
