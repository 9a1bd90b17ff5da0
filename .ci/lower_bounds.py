"""Print a pip constraints file that pins every requirement of pyproject.toml (dependencies and
every extra) to its declared lower bound: `name==X` for each `name>=X` (and `==X` as is).

    python .ci/lower_bounds.py > constraints.txt
    pip install -c constraints.txt -e ".[test]"

A requirement with no lower bound is an error: every range must name one that a test ran.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement


def lower_bounds(pyproject: Path) -> dict[str, str]:
    project = tomllib.loads(pyproject.read_text())["project"]
    requirements = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        requirements += extra
    pins: dict[str, str] = {}
    for text in requirements:
        req = Requirement(text)
        lows = [s.version for s in req.specifier if s.operator in (">=", "==", "~=")]
        if not lows:
            raise SystemExit(f"{text!r} in {pyproject} has no lower bound; give it one (>=X) that a test ran")
        name = req.name.lower().replace("_", "-")
        low = max(lows, key=lambda v: tuple(int(p) for p in v.split(".") if p.isdigit()))
        if pins.get(name, low) != low:
            raise SystemExit(f"{name} has two lower bounds in {pyproject}: {pins[name]} and {low}")
        pins[name] = low
    return pins


if __name__ == "__main__":
    root = Path(__file__).resolve().parents[1]
    for name, version in sorted(lower_bounds(root / "pyproject.toml").items()):
        print(f"{name}=={version}")
    sys.exit(0)
