"""netconvert and the on-disk cache: networks and route files named by a hash of their inputs.

Everything lands under `$MARL_DRIVE_CACHE` (default `~/.cache/marl_drive`). A network's
folder is named by a sha256 of its plain XML inputs, the netconvert options and the SUMO
version, so a changed parameter gives a new folder and an unchanged one is reused. Writers
build into a temporary name and `os.replace` it into place, so parallel processes may race
to build the same thing: one wins, the others use its result.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from importlib import metadata
from pathlib import Path

import sumo
import sumolib

from .errors import ScenarioError

NETCONVERT_OPTIONS = (
    "--offset.disable-normalization",
    "true",  # keep our coordinates as written
    "--no-turnarounds",
    "true",  # no U-turn connections at the ends of the roads
    "--no-internal-links",
    "false",  # keep junction-internal lanes (smooth turns)
)
NET_FILE = "net.net.xml"
INPUT_FILES = {"nodes": "nodes.nod.xml", "edges": "edges.edg.xml", "connections": "connections.con.xml"}
INPUT_FLAGS = {"nodes": "-n", "edges": "-e", "connections": "-x"}

netconvert_runs = 0
"""How many times this process has run netconvert (the tests check that the cache works)."""


def sumo_binary(tool: str) -> str:
    """Path of a real SUMO executable (`sumo`, `netconvert`, ...) from the eclipse-sumo wheel."""
    return os.path.join(sumo.SUMO_HOME, "bin", tool)


def sumo_version() -> str:
    return metadata.version("eclipse-sumo")


def cache_dir() -> Path:
    """`$MARL_DRIVE_CACHE`, or `~/.cache/marl_drive` when it is unset or empty."""
    return Path(os.environ.get("MARL_DRIVE_CACHE") or Path.home() / ".cache" / "marl_drive")


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def build_net(name: str, inputs: dict[str, str]) -> Path:
    """Cached `net.net.xml` built by netconvert from plain XML texts.

    `inputs` maps "nodes", "edges" and optionally "connections" to file contents. Returns the
    path of the network; netconvert runs only when no folder for these inputs exists yet.
    """
    global netconvert_runs
    key = _digest(json.dumps([sorted(inputs.items()), NETCONVERT_OPTIONS, sumo_version()]))
    final = cache_dir() / f"{name}-{key}"
    if (final / NET_FILE).is_file():
        return final / NET_FILE
    cache_dir().mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=cache_dir()))
    try:
        cmd = [sumo_binary("netconvert")]
        for kind, text in sorted(inputs.items()):
            (tmp / INPUT_FILES[kind]).write_text(text)
            cmd += [INPUT_FLAGS[kind], INPUT_FILES[kind]]
        cmd += [*NETCONVERT_OPTIONS, "-o", NET_FILE]
        netconvert_runs += 1
        done = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
        if done.returncode != 0 or not (tmp / NET_FILE).is_file():
            raise ScenarioError(
                f"netconvert failed building scenario {name!r} (exit {done.returncode}):\n{done.stderr.strip()}"
            )
        publish(tmp, final, NET_FILE)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final / NET_FILE


def publish(tmp: Path, final: Path, marker: str) -> None:
    """Move the folder `tmp`, built in full, to `final` in one rename; if another process put
    its own there first (its `marker` file exists), theirs stays."""
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    try:
        os.replace(tmp, final)
    except OSError:  # another process put the same thing in place first
        if not (final / marker).is_file():
            raise


def write_cached(folder: Path, prefix: str, suffix: str, text: str) -> Path:
    """Write `text` to `folder/prefix-<hash><suffix>` (once; atomically) and return the path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{prefix}-{_digest(text)}{suffix}"
    if not path.is_file():
        fd, tmp = tempfile.mkstemp(prefix=f".{prefix}-", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)
    return path


@functools.lru_cache(maxsize=32)
def _read_net(path: str, mtime_ns: int, size: int) -> sumolib.net.Net:
    return sumolib.net.readNet(path)


def read_net(path: Path) -> sumolib.net.Net:
    """The network parsed by sumolib (memoised per file version); failing raises ScenarioError."""
    try:
        st = os.stat(path)
        return _read_net(str(path), st.st_mtime_ns, st.st_size)
    except Exception as exc:  # sumolib raises whatever its XML parser raises
        raise ScenarioError(
            f"sumolib cannot read the network {str(path)!r}: "
            f"{type(exc).__name__}: {exc}; give a SUMO .net.xml "
            "(build one with netconvert)"
        ) from exc
