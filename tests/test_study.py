"""`marl-drive study scaling` on a tiny sweep: cells in subprocesses, resume, report, the
evaluated checkpoints and seeds, the report's statistics against its cells, crashed and
re-run cells."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from marl_drive.cli import main as cli_main
from marl_drive.train import ConfigError

TRAIN_ARGS = "model=small,scenario.params.episode_steps=40,algo.minibatch_size=8,algo.epochs=1"
TINY = [
    "n_agents=[1,2]",
    "share_params=[true]",
    "seeds=[0]",
    "frames=32",
    "env_steps=20",
    "eval_episodes=1",
    "eval_points=3",
    "num_envs=1",
    f"train_args=[{TRAIN_ARGS}]",
]


def test_tiny_scaling_sweep_resumes_and_reports(tmp_path, capsys):
    # IPPO and MAPPO, two cells at a time, two scenes with respawn in the N=2 cells' training.
    # 64 frames in batches of 16: 4 iterations; eval_points=3 fits 2 evenly spaced
    # checkpoints (iterations 2 and 4), never more than 3
    argv = [
        "study",
        "scaling",
        "name=tiny",
        f"root={tmp_path}",
        *TINY,
        "frames=64",
        "algo=[ppo,mappo]",
        "parallel=2",
        "num_envs=2",
    ]
    assert cli_main(argv) == 0
    root = tmp_path / "tiny"
    first = capsys.readouterr().out
    assert "[1/4] ppo-n01-shared-s0: training 64 frames of ppo" in first and "ETA" in first
    assert "mappo-n02-shared-s0: training 64 frames of mappo" in first
    cells = {p.name for p in (root / "cells").glob("*.json") if not p.name.endswith(".spec.json")}
    assert cells == {f"{a}-n0{n}-shared-s0.json" for a in ("ppo", "mappo") for n in (1, 2)}
    result = json.loads((root / "cells" / "mappo-n02-shared-s0.json").read_text())
    assert result["algo"] == "mappo" and result["n_agents"] == 2 and result["train_frames"] == 64
    assert result["respawn"] is True and result["num_envs"] == 2
    assert result["env_agent_steps_per_s"] > 0 and result["peak_rss_mb"] > 0 and result["curve"]
    assert 0.0 <= result["eval"]["success"] <= 1.0
    curve = result["eval_curve"]
    assert [c["frames"] for c in curve] == [32, 64]  # the checkpoints evaluated, the last included
    assert [c["agent_steps"] for c in curve] == [64, 128]
    assert 0 < curve[0]["wall_s"] < curve[1]["wall_s"] <= result["train_wall_s"] + 1.0
    spec = json.loads((root / "cells" / "mappo-n02-shared-s0.spec.json").read_text())
    assert "algo=mappo" in spec["overrides"] and "env.overrides.respawn=true" in spec["overrides"]
    assert sorted(p.name for p in (root / "runs" / "mappo-n02-shared-s0" / "checkpoints").glob("iter_*.pt")) == [
        "iter_000002.pt",
        "iter_000004.pt",
    ]
    assert result["eval_curve"][-1]["return"] == result["eval"]["return"]
    assert result["eval"]["seeds"] == [10_000]

    before = (root / "cells" / "ppo-n01-shared-s0.json").stat().st_mtime_ns
    assert cli_main(argv) == 0  # resume: nothing left to run
    second = capsys.readouterr().out
    assert second.count("done before, skipped") == 4 and "training" not in second
    assert (root / "cells" / "ppo-n01-shared-s0.json").stat().st_mtime_ns == before

    report = (root / "report.md").read_text()
    for label in ("| IPPO | 1 | shared |", "| IPPO | 2 | shared |", "| MAPPO | 1 | shared |", "| MAPPO | 2 | shared |"):
        assert label in report
    assert "mappo-n02-shared-s0" in report and "of each of 2 checkpoints per cell" in report
    assert report.index("| IPPO | 1 |") < report.index("| MAPPO | 1 |")
    for png in (
        "throughput.png",
        "env_throughput.png",
        "cost_per_agent_step.png",
        "learning_curves.png",
        "eval_curves.png",
        "eval_curves_agent_steps.png",
        "eval_curves_wall.png",
        "final_success.png",
        "final_collision.png",
    ):
        assert (root / png).read_bytes()[:4] == b"\x89PNG" and f"({png})" in report
    assert (root / "results.csv").read_text().count("\n") == 5  # header + 4 cells
    assert (root / "eval_curves.csv").read_text().count("\n") == 9  # header + 4 cells x 2 checkpoints

    # with no success anywhere there is no level to reach: no times, no plot of them
    assert not (root / "time_to_success.png").exists() or result["eval"]["success"] > 0

    # what the data say, written beside the cells, opens the report when it is written again;
    # a cell whose checkpoints reached some success gets its time to the levels
    (root / "findings.md").write_text("## Findings\n\nMore egos, more frames.")
    path = root / "cells" / "mappo-n02-shared-s0.json"
    edited = json.loads(path.read_text())
    edited["eval_curve"][0]["success"], edited["eval_curve"][1]["success"] = 0.5, 1.0
    edited["eval"]["success"] = 1.0
    path.write_text(json.dumps(edited))
    assert cli_main(argv) == 0
    report = (root / "report.md").read_text()
    assert report.index("More egos, more frames.") < report.index("## Setup")
    row = _row(report, "| MAPPO | 2 | shared |")
    second = edited["eval_curve"][1]  # 0.7 and 0.9 x the best 1.0: the first checkpoint's 0.5 falls short
    assert row[11] == "0.50" and row[12] == "0.75"  # Δ last, and late success: the mean of its 2 checkpoints
    assert row[13] == row[14] == f"{second['wall_s']:.0f} s, {second['agent_steps'] / 1e6:.2f}M (1/1)"
    assert _row(report, "| IPPO | 2 | shared |")[13] == "- (0/1)"
    assert (root / "time_to_success.png").read_bytes()[:4] == b"\x89PNG"

    # a cell of a study from before the algorithm was part of the grid (no algo in its name
    # or result) counts as the first algorithm's: the sweep resumes, the report keeps its row
    old = json.loads((root / "cells" / "ppo-n01-shared-s0.json").read_text())
    del old["algo"]
    (root / "cells" / "n01-shared-s0.json").write_text(json.dumps(old))
    (root / "cells" / "ppo-n01-shared-s0.json").rename(root / "cells" / "kept.json")
    (root / "cells" / "ppo-n01-shared-s0.spec.json").rename(root / "cells" / "n01-shared-s0.spec.json")
    capsys.readouterr()
    assert cli_main(argv) == 0
    assert capsys.readouterr().out.count("done before, skipped") == 4
    assert "| IPPO | 1 | shared |" in (root / "report.md").read_text()
    # it is credited to the algorithm its spec trained, and to no other
    from marl_drive.study import parse, result_path

    cfg = parse(argv[2:])
    assert result_path(root, cfg, {"name": "ppo-n01-shared-s0", "algo": "ppo"}).name == "n01-shared-s0.json"
    assert result_path(root, cfg, {"name": "mappo-n01-shared-s0", "algo": "mappo"}).name == "mappo-n01-shared-s0.json"
    (root / "cells" / "mappo-n01-shared-s0.json").unlink()
    assert result_path(root, cfg, {"name": "mappo-n01-shared-s0", "algo": "mappo"}).name == "mappo-n01-shared-s0.json"


def test_baselines_are_evaluated_at_every_n_on_the_cells_episodes_and_reported(tmp_path, capsys):
    argv = ["study", "scaling", "name=base", f"root={tmp_path}", *TINY, "seeds=[0,1]", "baselines=[sumo]"]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out
    assert "baseline-sumo-n02: evaluating sumo on" in out
    root = tmp_path / "base"
    b = json.loads((root / "cells" / "baseline-sumo-n02.json").read_text())
    assert b["kind"] == "baseline" and b["n_agents"] == 2
    cells = [json.loads((root / "cells" / f"ppo-n02-shared-s{s}.json").read_text()) for s in (0, 1)]
    assert b["eval"]["seeds"] == cells[0]["eval"]["seeds"] + cells[1]["eval"]["seeds"]  # the cells' episodes
    assert b["eval"]["episodes"] == 2
    report = (root / "report.md").read_text()
    row = _row(report, "| `sumo` | 2 |")
    assert row[2] == "2" and row[3].startswith(f"{b['eval']['success']:.2f} [")
    assert "| `sumo` | 1 |" in report and (root / "final_collision.png").is_file()
    assert cli_main([*argv[:-1], "baselines=[nope]"]) == 2
    assert "unknown" in capsys.readouterr().err


def test_a_second_run_of_a_finished_cell_reproduces_its_numbers_also_with_sampled_actions(tmp_path):
    """A finished cell run again gives the same numbers; with eval_deterministic=false its
    checkpoints are evaluated on actions drawn from the policy (seeded per episode), which
    reproduce too and differ from the most likely actions' evaluation of the same checkpoints."""
    base = ["study", "scaling", *TINY, "n_agents=[2]", "num_envs=2", "frames=64"]
    keys = ("frames", "success", "collision", "off_road", "return")

    def run(name: str, *extra: str, again: bool = False) -> dict:
        argv = [*base, f"name={name}", f"root={tmp_path}", *extra]
        path = tmp_path / name / "cells" / "ppo-n02-shared-s0.json"
        assert cli_main(argv) == 0
        first = json.loads(path.read_text())
        if again:
            path.unlink()
            assert cli_main(argv) == 0
            second = json.loads(path.read_text())
            assert second["train_frames"] == first["train_frames"] == 64
            assert [{k: c[k] for k in keys} for c in second["eval_curve"]] == [
                {k: c[k] for k in keys} for c in first["eval_curve"]
            ]
            returns = [[c.get("episode_return") for c in r["curve"]] for r in (first, second)]
            assert returns[0] == returns[1]
            assert second["eval"]["return"] == first["eval"]["return"]
        return first

    greedy = run("greedy", again=True)
    sampled = run("sampled", "eval_deterministic=false", again=True)
    assert greedy["eval_deterministic"] is True and sampled["eval_deterministic"] is False
    assert [c["episode_return"] for c in sampled["curve"] if "episode_return" in c] == [
        c["episode_return"] for c in greedy["curve"] if "episode_return" in c
    ]  # the same training, so the same checkpoints
    assert [c["return"] for c in sampled["eval_curve"]] != [c["return"] for c in greedy["eval_curve"]]
    report = (tmp_path / "sampled" / "report.md").read_text()
    assert "sampled (actions drawn from the policy, seeded) episodes" in report
    assert "deterministic episodes" in (tmp_path / "greedy" / "report.md").read_text()


def test_sampled_evaluation_of_dqn_is_refused():
    from marl_drive.study import parse

    with pytest.raises(ConfigError, match="eval_deterministic=false with algo dqn"):
        parse(["algo=[ppo,dqn]", "eval_deterministic=false"])


def _row(report: str, start: str) -> list[str]:
    line = next(x for x in report.splitlines() if x.startswith(start))
    return [c.strip() for c in line.strip("|").split("|")]


@pytest.mark.slow
def test_crashed_and_rerun_cells_start_clean_and_the_report_is_their_mean_and_interval(tmp_path, capsys):
    base = [
        "study",
        "scaling",
        "name=rerun",
        f"root={tmp_path}",
        "n_agents=[1]",
        "share_params=[true]",
        "env_steps=20",
        "eval_episodes=2",
        "eval_points=3",
        "num_envs=1",
    ]
    root = tmp_path / "rerun"
    # a cell that crashes: its traceback is kept, the report names it
    assert (
        cli_main([*base, "seeds=[0]", "frames=64", f"train_args=[{TRAIN_ARGS},'env.overrides={{safety: nope}}']"]) == 1
    )
    error = (root / "cells" / "ppo-n01-shared-s0.error.txt").read_text()
    assert "Traceback (most recent call last)" in error and "safety='nope' is not known" in error
    assert "Failed cells (rerun to retry): ppo-n01-shared-s0" in (root / "report.md").read_text()
    capsys.readouterr()
    # run again, fixed, with a second seed: both cells done, the failure forgotten
    assert cli_main([*base, "seeds=[0,1]", "frames=64", f"train_args=[{TRAIN_ARGS}]"]) == 0
    assert not list((root / "cells").glob("*.error.txt"))
    cells = [json.loads((root / "cells" / f"ppo-n01-shared-s{s}.json").read_text()) for s in (0, 1)]
    # each training seed is evaluated on episodes of its own
    assert cells[0]["eval"]["seeds"] == [10_000, 10_001] and cells[1]["eval"]["seeds"] == [10_002, 10_003]
    report = (root / "report.md").read_text()
    assert "Failed cells" not in report
    row = _row(report, "| IPPO | 1 | shared |")
    assert row[3] == "2"  # seeds
    for col, key, digits in (
        (4, "env_agent_steps_per_s", 0),
        (5, "train_agent_steps_per_s", 0),
        (9, "success", 2),
        (10, "collision", 2),
    ):
        values = np.array([c[key] if key in c else c["eval"][key] for c in cells])
        half = 12.706 * values.std(ddof=1) / np.sqrt(2)  # Student's t, 1 degree of freedom
        assert row[col] == f"{values.mean():.{digits}f} ± {half:.{digits}f}", (key, row[col])
    # a cell whose result is gone is run again, from an empty run folder: the 64-frame run's
    # checkpoints and CSV rows do not mix into the 32-frame one
    (root / "cells" / "ppo-n01-shared-s0.json").unlink()
    assert cli_main([*base, "seeds=[0,1]", "frames=32", f"train_args=[{TRAIN_ARGS}]"]) == 0
    out = capsys.readouterr().out
    assert "ppo-n01-shared-s0: training 32 frames" in out and "ppo-n01-shared-s1: done before, skipped" in out
    again = json.loads((root / "cells" / "ppo-n01-shared-s0.json").read_text())
    assert again["train_frames"] == 32
    assert [c["frames"] for c in again["eval_curve"]] == [16, 32]
    assert max(c["frames"] for c in again["curve"]) == 32
    assert sorted(p.name for p in (root / "runs" / "ppo-n01-shared-s0" / "checkpoints").glob("*.pt")) == [
        "iter_000001.pt",
        "iter_000002.pt",
    ]


def test_study_rejects_bad_arguments(tmp_path, capsys):
    assert cli_main(["study", "scaling", "n_agents=[]", f"root={tmp_path}"]) == 2
    assert cli_main(["study", "scaling", "frames=10", "train_args=[algo=nope]", f"root={tmp_path}"]) == 2
    assert cli_main(["study"]) == 2
    assert "n_agents" in capsys.readouterr().err


def test_a_failed_cell_is_recorded_and_the_sweep_goes_on(tmp_path, capsys):
    argv = ["study", "scaling", "name=fails", f"root={tmp_path}", "timeout_s=0.2", *TINY]
    assert cli_main(argv) == 1  # every cell timed out, each on its own
    root = tmp_path / "fails"
    out = capsys.readouterr().out
    assert out.count("FAILED") == 2 and "[2/2]" in out
    assert {p.name for p in (root / "cells").glob("*.error.txt")} == {
        "ppo-n01-shared-s0.error.txt",
        "ppo-n02-shared-s0.error.txt",
    }
    assert "Failed cells (rerun to retry): ppo-n01-shared-s0, ppo-n02-shared-s0" in (root / "report.md").read_text()


def _cell(algo, n, shared, seed, value, curve=()):
    return {
        "algo": algo,
        "n_agents": n,
        "share_params": shared,
        "seed": seed,
        "env_agent_steps_per_s": value,
        "train_frames_per_s": 2 * value,
        "us_per_agent_step_train": 1.0,
        "peak_rss_mb": 100.0,
        "wall_s": 1.0,
        "eval": {"success": curve[-1][1] if curve else 0.5, "collision": 0.0, "off_road": 0.0, "return": value},
        "eval_curve": [
            {"frames": f, "agent_steps": f * n, "wall_s": w, "success": s, "collision": 0.0} for f, s, w in curve
        ],
    }


def test_each_group_of_the_report_table_is_computed_from_its_own_cells():
    """The per-(algorithm, N, mode) statistics read the rows of that group, not those of another."""
    from marl_drive.study import _group

    table = _group(
        [
            _cell("ppo", 1, True, 0, 10.0),
            _cell("ppo", 1, True, 1, 20.0),
            _cell("ppo", 4, True, 0, 100.0),
            _cell("ppo", 4, False, 0, 7.0),
            _cell("mappo", 4, False, 0, 3.0),
        ]
    )
    assert set(table) == {("ppo", 1, True), ("ppo", 4, True), ("ppo", 4, False), ("mappo", 4, False)}
    assert list(table)[:3] == [("ppo", 1, True), ("ppo", 4, True), ("ppo", 4, False)]  # IPPO first, shared first
    row = table[("ppo", 1, True)]
    assert row["seeds"] == 2
    std = float(np.std([10.0, 20.0], ddof=1))
    assert row["env_agent_steps_per_s"] == pytest.approx((15.0, std, 12.706 * std / np.sqrt(2)))
    assert row["train_frames_per_s"][0] == 30.0
    assert row["train_agent_steps_per_s"][0] == 30.0  # N = 1
    assert table[("ppo", 4, True)]["env_agent_steps_per_s"] == (100.0, 0.0, None)  # one seed: no interval
    assert table[("ppo", 4, True)]["train_agent_steps_per_s"][0] == 800.0
    assert table[("ppo", 4, False)]["return"] == (7.0, 0.0, None)
    assert table[("mappo", 4, False)]["return"] == (3.0, 0.0, None)


def test_the_time_to_a_success_level_is_the_first_checkpoint_at_it_over_the_seeds_that_got_there():
    from marl_drive.study import _group, reach

    results = [
        # (frames, success, wall s) per evaluated checkpoint
        _cell("ppo", 2, True, 0, 1.0, [(100, 0.2, 10.0), (200, 0.8, 20.0), (300, 1.0, 30.0)]),
        _cell("ppo", 2, True, 1, 1.0, [(100, 0.6, 12.0), (200, 0.7, 24.0), (300, 0.9, 36.0)]),
        _cell("ppo", 8, True, 0, 1.0, [(100, 0.1, 40.0), (200, 0.2, 80.0), (300, 0.3, 120.0)]),
    ]
    out = reach(results, _group(results), [0.7, 0.9])
    assert out["best"] == pytest.approx(0.95)  # the best group's final mean success
    small, large = out["groups"][("ppo", 2, True)], out["groups"][("ppo", 8, True)]
    # 0.7 x 0.95 = 0.665: seed 0 at 20 s (200 frames), seed 1 at 24 s (200 frames)
    assert small[0.7] == pytest.approx({"level": 0.665, "reached": 2, "cells": 2, "wall_s": 22.0, "agent_steps": 400.0})
    # 0.9 x 0.95 = 0.855: seed 0 at 30 s, seed 1 at 36 s
    assert small[0.9]["wall_s"] == pytest.approx(33.0) and small[0.9]["reached"] == 2
    assert large[0.7] == {"level": pytest.approx(0.665), "reached": 0, "cells": 1, "wall_s": None, "agent_steps": None}


def test_late_success_is_each_seeds_mean_over_its_last_checkpoints_then_the_mean_over_seeds():
    """Where curves swing, the report's late success averages each seed's last checkpoints."""
    from marl_drive.study import _group, late_success

    swinging = _cell("ppo", 16, True, 0, 1.0, [(100, 0.9, 1.0), (200, 0.2, 2.0), (300, 0.8, 3.0), (400, 0.5, 4.0)])
    steady = _cell("ppo", 16, True, 1, 1.0, [(100, 0.1, 1.0), (200, 0.7, 2.0), (300, 0.7, 3.0), (400, 0.7, 4.0)])
    short = _cell("ppo", 2, True, 0, 1.0, [(100, 0.4, 1.0), (200, 1.0, 2.0)])
    assert late_success(swinging, 3) == pytest.approx(0.5)  # (0.2 + 0.8 + 0.5) / 3: the first point left out
    assert late_success(swinging, 1) == pytest.approx(0.5)  # the final value
    assert late_success(short, 3) == pytest.approx(0.7)  # fewer checkpoints than asked: all of them
    assert late_success(_cell("ppo", 2, True, 0, 1.0), 3) is None  # none evaluated
    row = _group([swinging, steady, short], late_points=3)[("ppo", 16, True)]
    std = float(np.std([0.5, 0.7], ddof=1))
    assert row["late_success"] == pytest.approx((0.6, std, 12.706 * std / np.sqrt(2)))
    assert row["success"][0] == pytest.approx(0.6)  # the finals: 0.5 and 0.7
    assert _group([swinging], late_points=2)[("ppo", 16, True)]["late_success"][0] == pytest.approx(0.65)


def test_the_t_interval_of_seeds():
    from marl_drive.eval.stats import t_half_width

    assert t_half_width([1.0]) is None
    assert t_half_width([0.0, 1.0]) == pytest.approx(12.706 * np.sqrt(0.5) / np.sqrt(2))
    assert t_half_width([0.5, 0.5, 0.5]) == 0.0
    values = np.arange(40.0)  # 39 degrees of freedom: past the table, t = 2.0227
    assert t_half_width(values) == pytest.approx(2.0227 * values.std(ddof=1) / np.sqrt(40), rel=1e-4)


def test_a_cells_batches_are_whole_scene_steps_and_divide_its_budget_where_they_can():
    from marl_drive.study import cells, frames_per_batch, parse, training_overrides
    from marl_drive.train.config import compose

    assert frames_per_batch(50_000, 8) == 1000
    assert frames_per_batch(2000, 8) == 400  # about 2000 / 4, a multiple of 8 that divides 2000
    assert frames_per_batch(64, 2) == 16
    assert frames_per_batch(97, 1) == 24  # a prime budget: the last batch runs past it
    for k in (1, 3, 8):
        cfg = parse([f"num_envs={k}", "frames=1000", "n_agents=[2]", "seeds=[0]"])
        over = training_overrides(cfg, cells(cfg)[0], Path("runs/x"))
        assert f"env.num_envs={k}" in over and "env.overrides.respawn=true" in over
        fpb = compose(over).collector.frames_per_batch  # passes the config's own checks
        assert fpb % k == 0
    # a user's PettingZoo env brings its own agents: no scenes or respawn for it
    cfg = parse(["train_args=[env.factory=pkg.mod:make_env]", "n_agents=[2]", "seeds=[0]"])
    over = training_overrides(cfg, cells(cfg)[0], Path("runs/x"))
    assert not any(o.startswith(("env.num_envs", "env.overrides.respawn")) for o in over)
