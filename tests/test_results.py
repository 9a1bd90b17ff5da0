"""The shipped checkpoints behind the results table (docs/results.md) reproduce their evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import benchmark_script

RESULTS = Path(__file__).resolve().parents[1] / "results"


def results_script():
    """benchmarks/results.py, the script that writes the table."""
    return benchmark_script("results")


@pytest.mark.parametrize("name", ["ppo-merge-s0", "sac-loop-s1", "dqn-intersection-s2", "ppo-roundabout-s0"])
def test_a_shipped_checkpoint_repeats_its_recorded_episode(name, tmp_path):
    from marl_drive.train.cli import evaluate

    recorded = json.loads((RESULTS / "eval" / f"{name}.json").read_text())
    first = next(r for r in recorded["results"] if r["episode_seed"] == 0)
    out = tmp_path / "eval.json"
    assert (
        evaluate(
            [
                f"checkpoint={RESULTS / 'checkpoints' / f'{name}.pt'}",
                "episodes=1",
                "seeds=[0]",
                "video=false",
                f"out={out}",
            ]
        )
        == 0
    )
    again = json.loads(out.read_text())
    assert again["frames"] == recorded["frames"] and again["algo"] == recorded["algo"]
    (episode,) = again["results"]
    assert episode["steps"] == first["steps"]
    for a, b in zip(episode["agents"], first["agents"], strict=True):
        assert (a["success"], a["collision"], a["off_road"]) == (b["success"], b["collision"], b["off_road"])
        assert a["return"] == pytest.approx(b["return"], rel=1e-5)


def test_the_results_table_is_the_recorded_evaluations():
    table = (RESULTS / "table.md").read_text()
    data = json.loads((RESULTS / "table.json").read_text())
    script = results_script()
    tables = {script.table_name(s, a): (s, a) for s, a in script.TABLES}
    assert set(data) == set(tables) >= {"merge", "loop", "intersection", "roundabout", "merge-continuous"}
    for scenario, rows in data.items():
        name, action = tables[scenario]
        assert f"**{name}**" + ("" if action == "lane" else f", {action} actions") in table
        for row in rows:
            if "seeds" not in row:  # a baseline: one evaluation
                recorded = json.loads((RESULTS / "eval" / f"{row['policy']}-{scenario}.json").read_text())["overall"]
                assert row["success"] == recorded["success"] and row["collision"] == recorded["collision"]
                assert f"{row['success']:.2f} [" in table
                continue
            assert len(row["seeds"]) == 3, row["seeds"]  # three training seeds per trained row
            for run, success, collision in zip(row["seeds"], row["success"], row["collision"], strict=True):
                recorded = json.loads((RESULTS / "eval" / f"{run}.json").read_text())
                assert recorded["episodes"] * len(recorded["seeds"]) >= 20
                assert (success, collision) == (recorded["overall"]["success"], recorded["overall"]["collision"])
                assert (RESULTS / "checkpoints" / f"{run}.pt").is_file()
            assert f"| {row['policy'].upper()} | 3 |" in table and f"{row['success_mean']:.2f} (" in table


def test_the_docs_page_shows_the_table():
    page = (RESULTS.parent / "docs" / "results.md").read_text()
    start, end = "<!-- results-table -->", "<!-- /results-table -->"
    shown = page[page.index(start) + len(start) : page.index(end)].strip()
    assert shown == (RESULTS / "table.md").read_text().strip(), "run: python benchmarks/results.py table"


def test_row_names_say_the_algorithm_scenario_and_action_type():
    script = results_script()
    assert script.parse_row("ppo-merge") == ("ppo", "merge", "lane")
    assert script.parse_row("sac-loop-continuous") == ("sac", "loop", "continuous")
    assert script.runs_of(["sac-loop-continuous"]) == [f"sac-loop-continuous-s{s}" for s in script.SEEDS]
    command = script.train_command("sac-loop-continuous-s1", 1000)
    assert {"algo=sac", "scenario=loop", "env.action=continuous", "seed=1"} <= set(command)
    assert not any(a.startswith("env.action=") for a in script.train_command("dqn-intersection-s0", 1000))
    with pytest.raises(SystemExit, match="unknown row"):
        script.runs_of(["dqn-merge-continuous"])  # DQN has no continuous rows
