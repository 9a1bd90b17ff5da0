"""The training command line: --help of train, eval and study scaling (generated from the
config schemas), config errors as one line with exit status 2, and progress printed while a
run goes on, whatever the logger."""

from __future__ import annotations

import dataclasses

import libsumo
import pytest

from marl_drive.cli import main as cli_main
from marl_drive.study import ScalingConfig
from marl_drive.train import cli as train_cli
from marl_drive.train import common, config, train_from_config
from marl_drive.train.cli import EvalConfig
from test_train_algorithms import fast_config

SECTIONS = [f for f in dataclasses.fields(config.TrainConfig) if dataclasses.is_dataclass(f.default_factory)]


@pytest.mark.parametrize(
    "schema",
    [
        config.TrainConfig,
        *(f.default_factory for f in SECTIONS),
        config.DQNConfig,
        config.PPOConfig,
        config.SACConfig,
        EvalConfig,
        ScalingConfig,
    ],
)
def test_every_config_key_has_a_description(schema):
    docs = config.field_docs(schema)
    keys = [f for f in dataclasses.fields(schema) if not dataclasses.is_dataclass(f.default_factory)]  # sections:
    missing = [f.name for f in keys if not docs.get(f.name)]  # their schema's docstring (checked here too)
    assert not missing, f"{schema.__name__}: no description (a comment on the field) for {missing}"
    assert schema.__doc__ and not schema.__doc__.startswith(schema.__name__ + "(")  # not the dataclass's own


def test_train_help_lists_groups_keys_defaults_descriptions_and_examples(capsys):
    assert cli_main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: marl-drive train")
    for group, preset in [("algo", "mappo"), ("scenario", "merge"), ("model", "small"), ("logger", "csv")]:
        assert f"  {group}:" in out and f"    {preset}" in out
    assert "loop (default)" in out and "ppo (default)" in out
    lines = out.splitlines()
    for f in SECTIONS:  # every key of every section, with its default and description on its line
        docs = config.field_docs(f.default_factory)
        for g in dataclasses.fields(f.default_factory):
            line = next((i for i, line in enumerate(lines) if line.startswith(f"  {f.name}.{g.name} = ")), None)
            assert line is not None, f"{f.name}.{g.name} missing"
            assert docs[g.name] in lines[line] + lines[line + 1]
    assert "  collector.total_frames = 100000" in out and "  seed = 0" in out
    for algo in config.ALGOS:
        assert f"algo={algo}:" in out
    assert "  algo.eps_anneal_frames = 20000" in out and "  algo.clip_epsilon = 0.2" in out
    assert "loss.weights may reweight: loss_objective, loss_critic, loss_entropy" in out
    assert "scenario.params of loop" in out and "episode_steps=1000" in out
    assert "examples:" in out and "marl-drive train algo=ppo scenario=merge" in out
    assert not libsumo.simulation.isLoaded()


def test_train_help_shows_the_defaults_under_the_other_overrides(capsys):
    assert cli_main(["train", "algo=sac", "algo.lr=0.001", "scenario=merge", "-h"]) == 0
    out = capsys.readouterr().out
    assert "algo=sac:" in out and "algo=dqn:" not in out
    assert "  algo.lr = 0.001" in out and "  scenario.name = merge" in out
    assert "loss.weights may reweight: loss_actor, loss_qvalue, loss_alpha" in out
    # a script's --help: its algorithm only
    assert train_cli.train(["--help"], algo="dqn") == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m marl_drive.train.dqn") and "algo=dqn:" in out and "algo=ppo:" not in out
    # bad overrides next to --help: the usual error
    assert cli_main(["train", "env.n_agent=3", "--help"]) == 2
    assert "n_agent" in capsys.readouterr().err


def test_eval_help(capsys):
    assert cli_main(["eval", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: marl-drive eval checkpoint=PATH")
    docs = config.field_docs(EvalConfig)
    for name in train_cli._EVAL_KEYS:
        line = next(line for line in out.splitlines() if line.startswith(f"  {name} = "))
        assert docs[name] in line
    assert "  episodes = 5" in out and "env_args" not in out
    assert "keep_lane" in out and "examples:" in out and "marl-drive eval policy=sumo" in out


def test_study_scaling_help(capsys):
    assert cli_main(["study", "scaling", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: marl-drive study scaling")
    assert "report.md" in out  # what it does
    docs = config.field_docs(ScalingConfig)
    for f in dataclasses.fields(ScalingConfig):
        line = next(line for line in out.splitlines() if line.startswith(f"  {f.name} = "))
        assert docs[f.name] in line
    assert "  n_agents = [1, 2, 4, 8, 16]" in out and "  frames = 20000" in out
    assert "examples:" in out and "marl-drive study scaling name=" in out
    assert cli_main(["study", "--help"]) == 0
    assert "scaling" in capsys.readouterr().out
    assert cli_main(["study"]) == 2  # no subcommand is still an error


@pytest.mark.parametrize(
    "algo, valid",
    [
        ("dqn", "['loss']"),
        ("ppo", "['loss_objective', 'loss_critic', 'loss_entropy']"),
        ("sac", "['loss_actor', 'loss_qvalue', 'loss_alpha']"),
    ],
)
def test_misspelt_loss_weight_is_a_one_line_config_error(tmp_path, capsys, algo, valid):
    argv = ["train", f"algo={algo}", "loss.weights={loss_entopy: 2.0}", f"run_dir={tmp_path / 'run'}"]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("marl-drive train: error: ") and "'loss_entopy'" in err and f"valid: {valid}" in err
    assert not libsumo.simulation.isLoaded() and not (tmp_path / "run").exists()


def test_loss_weight_without_an_entropy_bonus_says_so():
    with pytest.raises(config.ConfigError, match="entropy_coeff=0"):
        config.compose(["algo=ppo", "algo.entropy_coeff=0", "loss.weights={loss_entropy: 2.0}"])
    cfg = config.compose(["algo=sac", "loss.weights={loss_qvalue: 0.5}"])  # a valid one passes
    assert cfg.loss.weights.loss_qvalue == 0.5


def test_csv_run_prints_progress_while_it_runs(tmp_path, capsys, monkeypatch):
    """logger=csv turns the tqdm bar off: a line per iteration goes to stderr instead, each
    printed as its iteration ends, not when the run does."""
    seen = []
    end_iteration = common.end_iteration

    def spy(run, cfg, counters, state):
        seen.append((counters.iterations, capsys.readouterr().err))
        return end_iteration(run, cfg, counters, state)

    monkeypatch.setattr(common, "end_iteration", spy)
    from marl_drive.train import run as runs

    monkeypatch.setattr(runs, "PROGRESS_EVERY_S", 0.0)  # every iteration, however fast
    cfg = fast_config(tmp_path, "ppo", "scenario.params.episode_steps=10", "collector.total_frames=48")
    assert not cfg.logger.progress_bar and not cfg.logger.wandb  # the csv preset
    result = train_from_config(cfg)
    assert [k for k, _ in seen] == [1, 2, 3]
    for k, err in seen:  # printed by the end of its own iteration, while the run went on
        line = next(line for line in err.splitlines() if line.startswith("ppo merge: "))
        assert f"{16 * k}/48 frames" in line and f"iteration {k}," in line and " fps" in line and "return " in line
    episodes = result["counters"].episodes
    assert episodes >= 4 and f"episodes {episodes}," in seen[-1][1]
