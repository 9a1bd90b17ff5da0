"""What the tests read of other processes, from /proc (Linux): each process's parent and
command line."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path


def parent_of(pid: int) -> int | None:
    """The parent pid of `pid`, or None if it is gone (the field of /proc/PID/stat after the
    command name, which may hold spaces and parentheses itself)."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def processes() -> Iterator[tuple[int, int, list[str]]]:
    """(pid, parent pid, argv) of every process that is still there when read."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        pid = int(entry.name)
        parent = parent_of(pid)
        try:
            argv = [a.decode(errors="replace") for a in (entry / "cmdline").read_bytes().split(b"\0")]
        except OSError:
            continue
        if parent is not None:
            yield pid, parent, argv


def descends_from(pid: int, ancestor: int) -> bool:
    """Whether process `pid` was started, through any chain of parents, by `ancestor`."""
    while pid > 1:
        if pid == ancestor:
            return True
        parent = parent_of(pid)
        if parent is None:
            return False
        pid = parent
    return False
