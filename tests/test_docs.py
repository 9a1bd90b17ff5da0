"""The documentation site builds with warnings as errors, and every code example on its pages
(and in README.md) runs: see tests/docs_examples.py for what each kind of block must do."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.docs_examples import ROOT, check_without_running, pages, python_script, shell_commands

PYTHON_SCRIPTS = {p: script for p in pages() if (script := python_script(p))}  # page -> its examples, one script
COMMANDS = [c for p in pages() for c in shell_commands(p)]


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", WANDB_MODE="offline")
    env.pop("MARL_DRIVE_CONFIG_DIR", None)
    return env


@pytest.mark.skipif(shutil.which("mkdocs", path=str(Path(sys.executable).parent)) is None, reason="mkdocs")
def test_site_builds_strict(tmp_path):
    """`mkdocs build --strict`: a broken link, a page missing from the nav or an API reference
    to a name that does not exist fails the build."""
    mkdocs = str(Path(sys.executable).parent / "mkdocs")
    done = subprocess.run(
        [mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=dict(_env(), NO_MKDOCS_2_WARNING="1"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-6000:]
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "api" / "envs" / "index.html").is_file()


@pytest.mark.parametrize(
    "page",
    [
        # a page whose examples start Ray runs with the other Ray tests (marker `ray`)
        pytest.param(p, id=str(p.relative_to(ROOT)), marks=[pytest.mark.ray] if "import ray" in script else [])
        for p, script in PYTHON_SCRIPTS.items()
    ],
)
def test_python_examples_run(page, tmp_path):
    script = tmp_path / "examples.py"
    script.write_text(PYTHON_SCRIPTS[page])
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, f"{page.relative_to(ROOT)}'s python examples failed:\n{done.stderr[-6000:]}"


@pytest.mark.parametrize("where,argv", COMMANDS, ids=[w for w, _ in COMMANDS])
def test_shell_examples(where, argv, tmp_path, monkeypatch):
    monkeypatch.delenv("MARL_DRIVE_CONFIG_DIR", raising=False)
    if check_without_running(argv):
        return
    done = subprocess.run(
        [sys.executable, "-m", "marl_drive.cli", *argv],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, f"{where}: marl-drive {' '.join(argv)}\n{done.stdout[-2000:]}{done.stderr[-4000:]}"


def test_examples_are_found():
    """The collector itself: the README's python examples and train commands are among them."""
    assert ROOT / "README.md" in PYTHON_SCRIPTS
    assert any(w.startswith("README.md") and argv[0] == "train" for w, argv in COMMANDS)
