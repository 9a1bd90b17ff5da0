"""The code examples of the documentation (README.md and docs/**/*.md), found and checked.

What "checked" means, per fenced block:

- ```python blocks: every block of a page, in page order, joined into one script that runs in
  a fresh Python process in an empty folder (so one page's examples share their variables,
  as a reader running them top to bottom would). The script must exit 0.
- ```bash blocks: every line that starts with `marl-drive` (a `\\` continuation joins lines,
  a `# comment` is dropped):
  - `train`, `eval` and `study scaling` are composed and validated exactly as the command
    does before it starts a simulation (every key, type, preset and value check), but not
    run: their budgets are minutes to hours;
  - `view` and `zoo add` are parsed (they need a recording or a checkpoint of the reader's);
  - everything else (`scenarios`, `run`, `demo`, `zoo list`, `--version`, any `--help`) runs,
    in an empty folder, and must exit 0.
  Lines that do not start with `marl-drive` (pip, make, python scripts) are shown, not run.
- other languages (yaml, json, text) are not code to run.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>```+|~~~+)[ \t]*(?P<lang>[\w+-]*)[^\n]*$")
SHELL_LANGS = ("bash", "sh", "shell", "console")


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    code: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a markdown page (fences may be indented, as inside a list)."""
    out: list[Block] = []
    lines = page.read_text().splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = m["indent"], m["fence"], m["lang"].lower()
        body: list[str] = []
        j = i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence):
            text = lines[j]
            body.append(text[len(indent) :] if text.startswith(indent) else text.lstrip())
            j += 1
        if j == len(lines):
            raise ValueError(f"{page}:{i + 1}: a code block that is never closed")
        out.append(Block(page, i + 1, lang, "\n".join(body) + "\n"))
        i = j + 1
    return out


def python_script(page: Path) -> str:
    """The page's python blocks as one script (each block marked with where it comes from)."""
    parts = []
    for b in blocks(page):
        if b.lang in ("python", "py", "python3"):
            parts.append(f"# --- {b.where}\n{b.code}")
    return "\n".join(parts)


def shell_commands(page: Path) -> list[tuple[str, list[str]]]:
    """(where, argv after `marl-drive`) for every marl-drive line of the page's shell blocks."""
    out = []
    for b in blocks(page):
        if b.lang not in SHELL_LANGS:
            continue
        joined: list[tuple[int, str]] = []
        pending, start = "", 0
        for k, text in enumerate(b.code.splitlines()):
            text = text.removeprefix("$ ")
            if not pending:
                start = k
            if text.rstrip().endswith("\\"):
                pending += text.rstrip()[:-1] + " "
                continue
            joined.append((start, pending + text))
            pending = ""
        for k, text in joined:
            words = shlex.split(text, comments=True)
            for cut, w in enumerate(words):  # `a && b`, `a | b`: the first command only
                if w in ("&&", "||", "|", ";", ">", ">>", "2>&1"):
                    words = words[:cut]
                    break
            if words and words[0] == "marl-drive":
                out.append((f"{b.page.relative_to(ROOT)}:{b.line + 1 + k}", words[1:]))
    return out


def check_without_running(argv: list[str]) -> bool:
    """Validate a train / eval / study / view / zoo add command as the command itself does
    before its work starts; False for commands that are cheap enough to run instead."""
    if any(a in ("-h", "--help") for a in argv) or not argv:
        return False
    from marl_drive.train.config import take_config_dirs

    argv = take_config_dirs(list(argv))
    command, args = argv[0], argv[1:]
    if command == "train":
        from marl_drive.train.config import compose

        compose(args)
        return True
    if command == "eval":
        from marl_drive.train.cli import _eval_config

        _eval_config(args)
        return True
    if command == "study":
        from marl_drive import study
        from marl_drive.train.config import compose

        assert args and args[0] == "scaling", f"unknown study {args[:1]}"
        cfg = study.parse(args[1:])
        for cell in study.cells(cfg):
            compose(study.training_overrides(cfg, cell, Path("runs") / cell["name"]))
        return True
    if command == "view":
        assert len(args) >= 1, "marl-drive view DIR_OR_FILE"
        return True
    if command == "zoo" and args[:1] == ["add"]:
        assert len(args) == 3, "marl-drive zoo add CHECKPOINT NAME"
        return True
    return False
