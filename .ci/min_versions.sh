#!/usr/bin/env bash
# The lower bounds of pyproject.toml, tested: a fresh venv with every requirement (dependencies
# and extras) pinned to its declared minimum (.ci/lower_bounds.py), then the test suite in it.
# Not part of .ci/run (it installs a second environment); run it when a bound changes:
#   make min-versions                 # the fast suite (slow learning runs deselected)
#   bash .ci/min_versions.sh -q       # any pytest arguments: here the whole suite
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
VENV="${MIN_VENV:-$(mktemp -d /tmp/marl_drive-min.XXXXXX)}"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --upgrade pip packaging
"$VENV/bin/python" .ci/lower_bounds.py > "$VENV/constraints.txt"
"$VENV/bin/python" -m pip install --quiet "torch==2.13.0"
"$VENV/bin/python" -m pip install --quiet -c "$VENV/constraints.txt" -e ".[test]"
"$VENV/bin/python" -m pip freeze --all > "$VENV/freeze.txt"
"$VENV/bin/python" - "$VENV" <<'PY'  # show that the pins took: each constrained package's installed version
import sys
from pathlib import Path
from packaging.utils import canonicalize_name as canon

venv = Path(sys.argv[1])
want = dict(line.split("==") for line in (venv / "constraints.txt").read_text().split())
have = {canon(n): v for n, _, v in (line.partition("==") for line in (venv / "freeze.txt").read_text().split())}
print("at the lower bounds:", " ".join(f"{n}=={have.get(canon(n), '?')}" for n in want))
PY
export MARL_DRIVE_CACHE="$VENV/cache"  # networks built afresh by this environment's SUMO
[ $# -gt 0 ] || set -- -q -m "not slow"
"$VENV/bin/python" -m pytest "$@"
