"""`marl-drive study scaling` on a tiny sweep: cells in subprocesses, resume, report."""
from __future__ import annotations

import json

from marl_drive.cli import main as cli_main

TINY = ["n_agents=[1,2]", "share_params=[true]", "seeds=[0]", "frames=32", "env_steps=20", "eval_episodes=1",
        "train_args=[model=small,scenario.params.episode_steps=40,algo.minibatch_size=8,algo.epochs=1]"]


def test_tiny_scaling_sweep_resumes_and_reports(tmp_path, capsys):
    argv = ["study", "scaling", "name=tiny", f"root={tmp_path}", *TINY]
    assert cli_main(argv) == 0
    root = tmp_path / "tiny"
    first = capsys.readouterr().out
    assert "[1/2] n01-shared-s0: training 32 frames" in first and "ETA" in first
    cells = {p.name for p in (root / "cells").glob("*.json") if not p.name.endswith(".spec.json")}
    assert cells == {"n01-shared-s0.json", "n02-shared-s0.json"}
    result = json.loads((root / "cells" / "n02-shared-s0.json").read_text())
    assert result["n_agents"] == 2 and result["train_frames"] == 32
    assert result["env_agent_steps_per_s"] > 0 and result["peak_rss_mb"] > 0 and result["curve"]
    assert 0.0 <= result["eval"]["success"] <= 1.0
    assert [c["frames"] for c in result["eval_curve"]] == [16, 32]  # every checkpoint evaluated
    assert result["eval_curve"][-1]["return"] == result["eval"]["return"]

    before = (root / "cells" / "n01-shared-s0.json").stat().st_mtime_ns
    assert cli_main(argv) == 0  # resume: nothing left to run
    second = capsys.readouterr().out
    assert second.count("done before, skipped") == 2 and "training" not in second
    assert (root / "cells" / "n01-shared-s0.json").stat().st_mtime_ns == before

    report = (root / "report.md").read_text()
    assert "| 1 | shared |" in report and "| 2 | shared |" in report and "n02-shared-s0" in report
    for png in ("throughput.png", "env_throughput.png", "cost_per_agent_step.png", "learning_curves.png",
                "eval_curves.png", "final_success.png"):
        assert (root / png).read_bytes()[:4] == b"\x89PNG" and f"({png})" in report
    assert (root / "results.csv").read_text().count("\n") == 3  # header + 2 cells
    assert (root / "eval_curves.csv").read_text().count("\n") == 5  # header + 2 cells x 2 checkpoints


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
    assert {p.name for p in (root / "cells").glob("*.error.txt")} == {"n01-shared-s0.error.txt",
                                                                      "n02-shared-s0.error.txt"}
    assert "Failed cells (rerun to retry): n01-shared-s0, n02-shared-s0" in (root / "report.md").read_text()
