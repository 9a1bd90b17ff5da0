"""Training presets that bring settings of their own: `scenario=intersection` sets the env
(decision rate, deadline, collision weight, observations) and `algo_scenario/` PPO's batches
and DQN's and SAC's replay on it; command-line overrides win over both, other scenarios and
algorithms are untouched, and the settings reach the simulated env."""

from __future__ import annotations

from pathlib import Path

from marl_drive.train import compose
from marl_drive.train.common import env_factory
from marl_drive.train.config import CONFIG_DIR_ENV

PRESET_OBSERVATIONS = ["ego", "neighbors", "waypoints", "events", "signals", "junction_foes", "time_left"]


def plain(cfg):
    """The keys a scenario preset may set, as plain containers."""
    from omegaconf import OmegaConf

    return {
        "params": OmegaConf.to_container(cfg.scenario.params),
        "observations": list(cfg.env.observations),
        "overrides": OmegaConf.to_container(cfg.env.overrides),
    }


def test_the_intersection_preset_sets_the_env_and_ppos_batches():
    cfg = compose(["algo=ppo", "scenario=intersection"])
    assert cfg.scenario.name == "intersection"
    assert plain(cfg) == {
        "params": {"action_repeat": 5, "episode_steps": 120},
        "observations": PRESET_OBSERVATIONS,
        "overrides": {"done_on": {"reached_max_steps": True}, "reward_weights": {"collision": -300.0}},
    }
    assert (cfg.collector.frames_per_batch, cfg.algo.minibatch_size) == (4000, 1024)
    mappo = compose(["algo=mappo", "scenario=intersection"])
    assert mappo.algo.centralised_critic and (mappo.collector.frames_per_batch, mappo.algo.minibatch_size) == (
        4000,
        1024,
    )
    # DQN gets the env plus a time-out penalty, prioritised replay, 64 updates per batch,
    # and 3-step returns; not PPO's batches
    dqn, dqn_merge = compose(["algo=dqn", "scenario=intersection"]), compose(["algo=dqn", "scenario=merge"])
    want = plain(cfg)
    want["overrides"]["reward_weights"]["time_out"] = -100
    assert plain(dqn) == want and dqn.collector == dqn_merge.collector
    assert dqn.buffer.prioritized and not dqn_merge.buffer.prioritized
    assert (dqn.algo.updates_per_batch, dqn_merge.algo.updates_per_batch) == (64, 8)
    assert (dqn.algo.n_steps, dqn.algo.lr_anneal) == (3, False)
    assert (dqn_merge.algo.n_steps, dqn_merge.algo.lr_anneal) == (1, False)
    # SAC: prioritised replay, 64 updates per batch, 3-step returns, the temperature's own rate,
    # and a lower target entropy with lane actions only (with a Box it stays the default)
    sac, sac_merge = compose(["algo=sac", "scenario=intersection"]), compose(["algo=sac", "scenario=merge"])
    assert sac.buffer.prioritized and not sac_merge.buffer.prioritized and plain(sac) == plain(cfg)
    got = [(c.algo.updates_per_batch, c.algo.n_steps, c.algo.alpha_lr, c.algo.target_entropy) for c in (sac, sac_merge)]
    assert got == [(64, 3, 0.01, 0.7), (8, 1, None, None)]
    box = compose(["algo=sac", "scenario=intersection", "env.action=continuous"])
    assert (box.algo.n_steps, box.algo.target_entropy) == (3, None)
    assert compose(["algo=sac", "scenario=intersection", "algo.target_entropy=0.5"]).algo.target_entropy == 0.5


def test_other_scenarios_and_intersection_plain_have_the_common_settings():
    merge = compose(["algo=ppo", "scenario=merge"])
    for name in ("intersection_plain", "loop", "roundabout", "intersection_unsignalised"):
        cfg = compose(["algo=ppo", f"scenario={name}"])
        assert (
            plain(cfg)
            == plain(merge)
            == {
                "params": {},
                "observations": ["ego", "neighbors", "waypoints", "events"],
                "overrides": {},
            }
        ), name
        assert cfg.collector == merge.collector and cfg.algo == merge.algo, name
    assert compose(["scenario=intersection_plain"]).scenario.name == "intersection"


def test_command_line_overrides_win_over_the_presets():
    cfg = compose(
        [
            "algo=ppo",
            "scenario=intersection",
            "collector.frames_per_batch=1000",
            "algo.minibatch_size=256",
            "scenario.params.action_repeat=1",
            "env.observations=[ego,time_left]",
            # `+KEY=` where the preset has KEY: Hydra would refuse it, the config takes it
            "+env.overrides.reward_weights.collision=-100",
            "env.overrides.done_on.reached_max_steps=false",
            "+env.overrides.reward_weights.goal=5",
        ]
    )
    assert (cfg.collector.frames_per_batch, cfg.algo.minibatch_size) == (1000, 256)
    assert plain(cfg) == {
        "params": {"action_repeat": 1, "episode_steps": 120},
        "observations": ["ego", "time_left"],
        "overrides": {"done_on": {"reached_max_steps": False}, "reward_weights": {"collision": -100, "goal": 5}},
    }


def test_a_users_algo_scenario_preset_is_picked_for_its_pair(tmp_path, monkeypatch):
    monkeypatch.delenv(CONFIG_DIR_ENV, raising=False)
    folder = tmp_path / "my_configs"
    (folder / "scenario").mkdir(parents=True)
    (folder / "algo_scenario").mkdir()
    (folder / "scenario" / "busy_merge.yaml").write_text(
        "defaults:\n  - scenario_schema\nname: merge\nparams: {flow_rate: 1200}\n"
    )
    (folder / "algo_scenario" / "ppo_busy_merge.yaml").write_text(
        "# @package _global_\ncollector:\n  frames_per_batch: 500\nalgo:\n  epochs: 2\n"
    )
    ppo = compose(["algo=ppo", "scenario=busy_merge"], config_dirs=[folder])
    assert (ppo.collector.frames_per_batch, ppo.algo.epochs) == (500, 2)
    other = compose(["algo=sac", "scenario=busy_merge"], config_dirs=[folder])
    assert other.collector == compose(["algo=sac"]).collector
    assert compose(["algo=ppo", "scenario=merge"], config_dirs=[folder]).collector.frames_per_batch == 1000


def test_the_preset_reaches_the_simulated_env():
    cfg = compose(["algo=ppo", "scenario=intersection", "env.n_agents=2", "env.num_envs=2"])
    env = env_factory(cfg)()
    try:
        core = env.core
        assert (core.built.action_repeat, core.built.episode_steps) == (5, 120)
        assert core.config.done_on["reached_max_steps"] and core.config.reward_weights["collision"] == -300.0
        assert core.config.observations == tuple(PRESET_OBSERVATIONS)
        observation = env.observation_spec["agents", "observation"]
        assert {"signals", "junction_foes", "time_left"} <= set(observation.keys())
        td = env.reset()
        assert td["agents", "observation", "time_left"].shape[:2] == (2, 2)
    finally:
        env.close()


def test_the_committed_intersection_study_reruns_with_the_settings_it_ran_with(tmp_path):
    """The committed sweep predates the intersection preset: its study.yaml names
    intersection_plain, so that its cells compose as they did when they ran."""
    from omegaconf import OmegaConf

    from marl_drive.study import ScalingConfig, cells, training_overrides

    study = Path(__file__).resolve().parents[1] / "docs" / "results" / "scaling_intersection" / "study.yaml"
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ScalingConfig), OmegaConf.load(study)))
    for cell in cells(cfg)[:: len(cells(cfg)) // 4]:  # IPPO and MAPPO cells among them
        composed = compose(training_overrides(cfg, cell, tmp_path / cell["name"]))
        assert composed.scenario.name == "intersection" and composed.algo.minibatch_size == 256
        assert plain(composed)["observations"] == ["ego", "neighbors", "waypoints", "events"]
        assert plain(composed)["params"] == {} and plain(composed)["overrides"] == {"respawn": True}


def test_train_help_lists_the_presets_with_their_settings(capsys):
    from marl_drive.cli import main

    assert main(["train", "scenario=intersection", "--help"]) == 0
    out = capsys.readouterr().out
    assert "ppo_intersection" in out and "intersection_plain" in out
    assert "env.overrides.reward_weights.collision=-300.0" in out  # the intersection preset's note
