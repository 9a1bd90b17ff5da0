"""The shipped checkpoints behind the results table (docs/results.md) reproduce their evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parents[1] / "results"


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
    assert set(data) == {"merge", "loop", "intersection", "roundabout"}
    for scenario, rows in data.items():
        assert f"**{scenario}**" in table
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
