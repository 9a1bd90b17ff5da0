"""docs/training/configs.md is what `marl_drive.train.reference` generates from the config
schemas, so a key added, removed or re-described in the code shows on the page."""

from __future__ import annotations

import dataclasses

from marl_drive.study import ScalingConfig
from marl_drive.train import config, reference
from marl_drive.train.cli import EvalConfig
from tests.docs_examples import ROOT

PAGE = ROOT / reference.PAGE


def test_configs_page_is_up_to_date(monkeypatch):
    monkeypatch.delenv(config.CONFIG_DIR_ENV, raising=False)
    expected = reference.reference_markdown()
    assert PAGE.read_text() == expected, (
        f"{reference.PAGE} differs from what the config schemas give; regenerate it with "
        f"`{reference.REGENERATE}` (from the repository root) and commit it"
    )


def _section(page: str, anchor: str) -> str:
    """The page's text from the heading with `{#anchor}` to the next heading of its level."""
    lines = page.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("#") and f"{{#{anchor}}}" in line)
    level = len(lines[first].split(" ")[0])
    ends = [i for i in range(first + 1, len(lines)) if _heading_level(lines[i]) and _heading_level(lines[i]) <= level]
    return "\n".join(lines[first : ends[0] if ends else len(lines)])


def _heading_level(line: str) -> int:
    """1 to 6 for a markdown heading line, else 0."""
    marks = line.split(" ")[0]
    return len(marks) if marks and set(marks) == {"#"} else 0


def test_every_key_has_a_row_in_its_section(monkeypatch):
    monkeypatch.delenv(config.CONFIG_DIR_ENV, raising=False)
    page = reference.reference_markdown()
    top = _section(page, "top-level")
    for f in dataclasses.fields(config.TrainConfig):
        schema = f.default_factory
        if dataclasses.is_dataclass(schema):
            text = _section(page, f.name)
            for g in dataclasses.fields(schema):
                assert f"| `{f.name}.{g.name}` |" in text, f"{f.name}.{g.name}"
        else:
            assert f"| `{f.name}` |" in top, f.name
    for name, schema in (("ppo", config.PPOConfig), ("dqn", config.DQNConfig), ("sac", config.SACConfig)):
        text = _section(page, f"algo-{name}")
        for g in dataclasses.fields(schema):
            assert f"| `algo.{g.name}` |" in text, f"algo={name}: algo.{g.name}"
    for anchor, schema, skip in (("eval-command", EvalConfig, {"env_args"}), ("study-scaling", ScalingConfig, set())):
        text = _section(page, anchor)
        for g in dataclasses.fields(schema):
            assert (f"| `{g.name}` |" in text) != (g.name in skip), f"{schema.__name__}: {g.name}"


def test_check_mode_reports_a_stale_page(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(config.CONFIG_DIR_ENV, raising=False)
    stale = tmp_path / "configs.md"
    stale.write_text("# Configuration keys\n")
    assert reference.main(["--check", str(stale)]) == 1
    assert reference.REGENERATE in capsys.readouterr().err
    assert reference.main([str(stale)]) == 0
    assert reference.main(["--check", str(stale)]) == 0
