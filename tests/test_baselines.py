"""The `sumo` baseline (egos handed to SUMO's own driver models) and baseline evaluation
with confidence intervals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from marl_drive.policies import make_policy


def _outcomes(env, policy, episodes: int) -> tuple[int, int, int]:
    """(episodes where every ego reached its goal, ego goals, ego collisions)."""
    all_goal = goals = collisions = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        final = {}
        while env.agents:
            obs, _, term, trunc, infos = env.step(policy(obs))
            final.update({a: infos[a]["events"] for a in infos if term[a] or trunc[a]})
        g = sum(e["reached_goal"] for e in final.values())
        goals += g
        collisions += sum(e["collision"] for e in final.values())
        all_goal += g == env.core.n
    return all_goal, goals, collisions


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_sumo_driver_reaches_the_goal_at_least_as_often_as_keep_lane(make, action):
    env = make("merge", n_agents=4, seed=0, action=action, safety="on")
    keep = _outcomes(env, make_policy("keep_lane", env), 3)
    sumo = _outcomes(env, make_policy("sumo", env), 3)
    assert env.core.sumo_driven.all()
    assert sumo[0] == 3 and sumo[2] == 0  # every ego home, nobody crashed
    assert sumo[0] >= keep[0] and sumo[2] <= keep[2]
    if action == "continuous":  # pure pursuit on the ramp's lane runs into the merge
        assert sumo[0] > keep[0]


def test_sumo_driven_egos_ignore_their_actions_and_can_be_handed_back(make):
    env = make("merge", n_agents=2, seed=0, action="continuous", safety="on")
    env.core.set_sumo_driven(np.array([True, False]))
    obs, _ = env.reset(seed=0)
    hard_left = np.array([0.0, 1.0, 1.0], np.float32)  # full brake, full left steering
    for _ in range(30):
        obs, _, term, trunc, infos = env.step({a: hard_left for a in env.agents})
    assert "ego_0" in env.agents and infos["ego_0"]["route_progress"] > 30.0  # SUMO kept driving it
    assert not any(infos["ego_0"]["events"].values())
    c = env.core.controller  # the bicycle state follows SUMO's
    assert abs(c.z[0] - env.core.ego.z[0]) < 1e-6 and c.speed[0] == pytest.approx(env.core.ego.speed[0])
    env.core.set_sumo_driven(np.zeros(2, bool))  # back to our own control mid-episode
    obs, *_ = env.step({a: np.array([0.0, 1.0, 0.0], np.float32) for a in env.agents})
    assert env.core.ego.speed[0] < c.speed[0] + 1e-6
    with pytest.raises(ValueError, match=r"\(2,\) bool mask"):
        env.core.set_sumo_driven([True])
    make_policy("keep_lane", env)  # any other policy takes the egos back
    assert not env.core.sumo_driven.any()


def test_eval_of_a_baseline_gives_rates_with_confidence_intervals(tmp_path, capsys):
    from marl_drive.train.cli import evaluate

    out = tmp_path / "eval.json"
    assert (
        evaluate(
            [
                "policy=sumo",
                "scenario=merge",
                "env.n_agents=2",
                "episodes=2",
                "seeds=[0,1]",
                "video=false",
                "env.overrides.safety=on",
                f"out={out}",
            ]
        )
        == 0
    )
    summary = json.loads(out.read_text())
    assert summary["policy"] == "sumo" and summary["seeds"] == [0, 1] and summary["episodes"] == 4
    assert [r["episode_seed"] for r in summary["results"]] == [0, 1, 1000, 1001]
    overall, ci = summary["overall"], summary["ci95"]
    assert overall["success"] == 1.0 and overall["collision"] == 0.0 and overall["route_completion"] == 1.0
    for key in ("success", "collision", "off_road", "mean_speed", "route_completion", "return"):
        assert ci[key][0] <= overall[key] <= ci[key][1]
    lo, hi = summary["wilson95"]["success"]
    assert 0.5 < lo < hi == 1.0  # 8 of 8 ego-episodes
    printed = capsys.readouterr().out
    assert "policy sumo on merge with 2 egos" in printed and "bootstrap" in printed


def test_eval_puts_the_baselines_beside_the_policy_on_the_same_episodes(tmp_path, capsys):
    """baselines=[...]: each baseline runs the same episodes; the table prints them beside
    the evaluated policy, and eval.json keeps their rates (equal to evaluating them alone)."""
    from marl_drive.train.cli import evaluate

    common = [
        "scenario=loop",
        "env.n_agents=4",
        "episodes=2",
        "video=false",
        "scenario.params.episode_steps=300",
        "env.overrides.safety=off",
    ]
    out = tmp_path / "eval.json"
    assert evaluate(["policy=sumo", *common, "baselines=[random,keep_lane]", f"out={out}"]) == 0
    summary = json.loads(out.read_text())
    assert list(summary["baselines"]) == ["random", "keep_lane"]
    alone = tmp_path / "random.json"
    assert evaluate(["policy=random", *common, f"out={alone}"]) == 0
    assert summary["baselines"]["random"]["overall"] == json.loads(alone.read_text())["overall"]
    assert summary["baselines"]["random"]["overall"]["collision"] > summary["overall"]["collision"]
    table = capsys.readouterr().out.split("compared on the same 2 episodes")[1].splitlines()
    assert [line.split()[0] for line in table[2:5]] == ["sumo", "random", "keep_lane"]


def test_on_the_endless_loop_success_is_reaching_the_time_limit_unharmed(tmp_path):
    from marl_drive.train.cli import evaluate

    rates = {}
    for policy in ("sumo", "random"):
        out = tmp_path / f"{policy}.json"
        assert (
            evaluate(
                [
                    f"policy={policy}",
                    "scenario=loop",
                    "env.n_agents=4",
                    "episodes=2",
                    "video=false",
                    "scenario.params.episode_steps=300",
                    "env.overrides.safety=off",
                    f"out={out}",
                ]
            )
            == 0
        )
        summary = json.loads(out.read_text())
        assert summary["overall"]["route_completion"] is None  # no goal on the loop
        for r in summary["results"]:
            for a in r["agents"]:
                assert a["success"] == (not (a["collision"] or a["off_road"]))
        rates[policy] = summary["overall"]
    assert rates["sumo"]["success"] == 1.0 and rates["sumo"]["collision"] == 0.0
    assert rates["random"]["collision"] > 0.0 and rates["random"]["success"] < 1.0


def test_on_the_endless_loop_an_ego_that_stands_still_is_no_success(torchrl_env):
    """Reaching the loop's time limit unharmed is a success only for an ego that drives: one
    that brakes the whole episode is flagged not_moving, as it would be on the road."""
    import torch

    from marl_drive.eval.rollouts import run_episodes

    env = torchrl_env("loop", n_agents=2, action="continuous", episode_steps=120, not_moving_seconds=5.0)

    def brake(td):
        td.set(("agents", "action"), torch.tensor([[0.0, 1.0, 0.0]] * 2))  # throttle 0, brake 1
        return td

    (episode,) = run_episodes(env, brake, 1, seed=0)[0]
    assert episode["steps"] == 120
    for agent in episode["agents"]:
        assert not (agent["collision"] or agent["off_road"]) and agent["mean_speed"] < 0.5
        assert agent["success"] is False


def test_wilson_interval():
    from marl_drive.train.common import wilson_interval

    assert wilson_interval(0, 10)[0] == 0.0 and 0.2 < wilson_interval(0, 10)[1] < 0.35
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(1 - hi) and 0.40 < lo < 0.41


@pytest.mark.parametrize(
    "argv, message",
    [
        (["episodes=2"], "checkpoint=PATH .* or policy=NAME"),
        (["policy=sumo", "checkpoint=x.pt"], "one of them"),
        (["checkpoint=x.pt", "scenario=merge"], "brings its own scenario"),
        (["policy=sumo", "seeds=[]"], "non-empty list"),
        (["policy=sumo", "baselines=[random,keep_lan]"], r"unknown \['keep_lan'\]"),
        (["policy=random", "deterministic=false"], "choose their own actions"),
    ],
)
def test_eval_argument_errors(argv, message):
    from marl_drive.train.cli import _eval_config
    from marl_drive.train.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        _eval_config(argv)
