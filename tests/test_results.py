"""The shipped checkpoints behind the results table (docs/results.md) reproduce their evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.mark.parametrize("name", ["ppo-merge", "sac-merge", "dqn-intersection"])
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
    for scenario, rows in data.items():
        assert f"**{scenario}**" in table
        for row in rows:
            name = row["label"].split()[0].strip("`").lower()
            recorded = json.loads((RESULTS / "eval" / f"{name}-{scenario}.json").read_text())["overall"]
            assert row["success"] == recorded["success"] and row["collision"] == recorded["collision"]
            assert f"{row['success']:.2f} [" in table
