"""`marl-drive study scaling` on a tiny sweep: cells in subprocesses, resume, report, the
evaluated checkpoints and seeds, the report's statistics against its cells, crashed and
re-run cells."""

from __future__ import annotations

import json

import numpy as np
import pytest

from marl_drive.cli import main as cli_main

TRAIN_ARGS = "model=small,scenario.params.episode_steps=40,algo.minibatch_size=8,algo.epochs=1"
TINY = [
    "n_agents=[1,2]",
    "share_params=[true]",
    "seeds=[0]",
    "frames=32",
    "env_steps=20",
    "eval_episodes=1",
    f"train_args=[{TRAIN_ARGS}]",
]


def test_tiny_scaling_sweep_resumes_and_reports(tmp_path, capsys):
    # 64 frames in batches of 16: 4 iterations; eval_points=3 (the default) fits 2 evenly
    # spaced checkpoints (iterations 2 and 4), never more than 3
    argv = ["study", "scaling", "name=tiny", f"root={tmp_path}", *TINY, "frames=64"]
    assert cli_main(argv) == 0
    root = tmp_path / "tiny"
    first = capsys.readouterr().out
    assert "[1/2] n01-shared-s0: training 64 frames" in first and "ETA" in first
    cells = {p.name for p in (root / "cells").glob("*.json") if not p.name.endswith(".spec.json")}
    assert cells == {"n01-shared-s0.json", "n02-shared-s0.json"}
    result = json.loads((root / "cells" / "n02-shared-s0.json").read_text())
    assert result["n_agents"] == 2 and result["train_frames"] == 64
    assert result["env_agent_steps_per_s"] > 0 and result["peak_rss_mb"] > 0 and result["curve"]
    assert 0.0 <= result["eval"]["success"] <= 1.0
    assert [c["frames"] for c in result["eval_curve"]] == [32, 64]  # the checkpoints evaluated, the last included
    assert sorted(p.name for p in (root / "runs" / "n02-shared-s0" / "checkpoints").glob("iter_*.pt")) == [
        "iter_000002.pt",
        "iter_000004.pt",
    ]
    assert result["eval_curve"][-1]["return"] == result["eval"]["return"]
    assert result["eval"]["seeds"] == [10_000]

    before = (root / "cells" / "n01-shared-s0.json").stat().st_mtime_ns
    assert cli_main(argv) == 0  # resume: nothing left to run
    second = capsys.readouterr().out
    assert second.count("done before, skipped") == 2 and "training" not in second
    assert (root / "cells" / "n01-shared-s0.json").stat().st_mtime_ns == before

    report = (root / "report.md").read_text()
    assert "| 1 | shared |" in report and "| 2 | shared |" in report and "n02-shared-s0" in report
    assert "of each of 2 checkpoints per cell" in report
    for png in (
        "throughput.png",
        "env_throughput.png",
        "cost_per_agent_step.png",
        "learning_curves.png",
        "eval_curves.png",
        "final_success.png",
    ):
        assert (root / png).read_bytes()[:4] == b"\x89PNG" and f"({png})" in report
    assert (root / "results.csv").read_text().count("\n") == 3  # header + 2 cells
    assert (root / "eval_curves.csv").read_text().count("\n") == 5  # header + 2 cells x 2 checkpoints


def _row(report: str, start: str) -> list[str]:
    line = next(x for x in report.splitlines() if x.startswith(start))
    return [c.strip() for c in line.strip("|").split("|")]


@pytest.mark.slow
def test_crashed_and_rerun_cells_start_clean_and_the_report_is_their_mean_and_std(tmp_path, capsys):
    base = [
        "study",
        "scaling",
        "name=rerun",
        f"root={tmp_path}",
        "n_agents=[1]",
        "share_params=[true]",
        "env_steps=20",
        "eval_episodes=2",
    ]
    root = tmp_path / "rerun"
    # a cell that crashes: its traceback is kept, the report names it
    assert (
        cli_main([*base, "seeds=[0]", "frames=64", f"train_args=[{TRAIN_ARGS},'env.overrides={{safety: nope}}']"]) == 1
    )
    error = (root / "cells" / "n01-shared-s0.error.txt").read_text()
    assert "Traceback (most recent call last)" in error and "safety='nope' is not known" in error
    assert "Failed cells (rerun to retry): n01-shared-s0" in (root / "report.md").read_text()
    capsys.readouterr()
    # run again, fixed, with a second seed: both cells done, the failure forgotten
    assert cli_main([*base, "seeds=[0,1]", "frames=64", f"train_args=[{TRAIN_ARGS}]"]) == 0
    assert not list((root / "cells").glob("*.error.txt"))
    cells = [json.loads((root / "cells" / f"n01-shared-s{s}.json").read_text()) for s in (0, 1)]
    # each training seed is evaluated on episodes of its own
    assert cells[0]["eval"]["seeds"] == [10_000, 10_001] and cells[1]["eval"]["seeds"] == [10_002, 10_003]
    report = (root / "report.md").read_text()
    assert "Failed cells" not in report
    row = _row(report, "| 1 | shared |")
    assert row[2] == "2"  # seeds
    for col, key, digits in (
        (3, "env_agent_steps_per_s", 0),
        (4, "train_frames_per_s", 0),
        (8, "success", 2),
        (9, "collision", 2),
        (11, "return", 2),
    ):
        values = np.array([c[key] if key in c else c["eval"][key] for c in cells])
        assert row[col] == f"{values.mean():.{digits}f} ± {values.std(ddof=1):.{digits}f}", (key, row[col])
    # a cell whose result is gone is run again, from an empty run folder: the 64-frame run's
    # checkpoints and CSV rows do not mix into the 32-frame one
    (root / "cells" / "n01-shared-s0.json").unlink()
    assert cli_main([*base, "seeds=[0,1]", "frames=32", f"train_args=[{TRAIN_ARGS}]"]) == 0
    out = capsys.readouterr().out
    assert "n01-shared-s0: training 32 frames" in out and "n01-shared-s1: done before, skipped" in out
    again = json.loads((root / "cells" / "n01-shared-s0.json").read_text())
    assert again["train_frames"] == 32
    assert [c["frames"] for c in again["eval_curve"]] == [16, 32]
    assert max(c["frames"] for c in again["curve"]) == 32
    assert sorted(p.name for p in (root / "runs" / "n01-shared-s0" / "checkpoints").glob("*.pt")) == [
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
        "n01-shared-s0.error.txt",
        "n02-shared-s0.error.txt",
    }
    assert "Failed cells (rerun to retry): n01-shared-s0, n02-shared-s0" in (root / "report.md").read_text()


def test_each_group_of_the_report_table_is_computed_from_its_own_cells():
    """The per-(N, mode) statistics read the rows of that group, not those of another group."""
    from marl_drive.study import _group

    def cell(n, shared, seed, value):
        return {
            "n_agents": n,
            "share_params": shared,
            "seed": seed,
            "env_agent_steps_per_s": value,
            "train_frames_per_s": 2 * value,
            "us_per_agent_step_train": 1.0,
            "peak_rss_mb": 100.0,
            "wall_s": 1.0,
            "eval": {"success": 0.5, "collision": 0.0, "off_road": 0.0, "return": value},
        }

    table = _group([cell(1, True, 0, 10.0), cell(1, True, 1, 20.0), cell(4, True, 0, 100.0), cell(4, False, 0, 7.0)])
    assert set(table) == {(1, True), (4, True), (4, False)}
    assert table[(1, True)]["seeds"] == 2
    assert table[(1, True)]["env_agent_steps_per_s"] == (15.0, float(np.std([10.0, 20.0], ddof=1)))
    assert table[(1, True)]["train_frames_per_s"][0] == 30.0
    assert table[(4, True)]["env_agent_steps_per_s"] == (100.0, 0.0)  # one seed: no spread
    assert table[(4, False)]["return"] == (7.0, 0.0)
