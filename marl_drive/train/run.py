"""A training run's folder: counters, loggers (wandb offline, CSV), progress, provenance."""

from __future__ import annotations

import json
import os
import platform
import secrets
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from .config import to_dict

PACKAGES = (
    "marl_drive",
    "torch",
    "torchrl",
    "tensordict",
    "numpy",
    "gymnasium",
    "pettingzoo",
    "libsumo",
    "eclipse-sumo",
    "hydra-core",
    "omegaconf",
    "wandb",
    "numba",
)


@dataclass
class Counters:
    """A run's progress: saved in every checkpoint, restored by `resume`."""

    frames: int = 0  # env steps collected (each holds n_agents agent-steps)
    iterations: int = 0
    updates: int = 0  # optimiser steps
    episodes: int = 0
    worker_restarts: int = 0  # dead collection workers replaced (their batch dropped)


PROGRESS_EVERY_S = 2.0  # progress lines (logger.progress_bar=false): at most one per this many seconds


class Run:
    """A run folder with its loggers (wandb offline, CSV) and progress on stderr, whatever
    the loggers: a tqdm bar (logger.progress_bar=true) or else a line per iteration (the
    first and the last always, the others at most one per PROGRESS_EVERY_S seconds)."""

    def __init__(self, cfg: DictConfig, directory: Path, loggers: list, total_frames: int, initial_frames: int):
        self.cfg, self.dir, self.loggers = cfg, directory, loggers
        self.t0, self.frames0 = time.perf_counter(), initial_frames
        self.total_frames = total_frames
        self.saved_iteration: int | None = None  # the iteration of the last checkpoint written
        self.last_line: float | None = None  # when the last progress line was printed
        self.bar = None
        if cfg.logger.progress_bar:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total_frames,
                initial=initial_frames,
                unit="frames",
                dynamic_ncols=True,
                desc=f"{cfg.algo.name} {env_name(cfg)}",
            )

    def log(self, metrics: dict, counters: Counters) -> None:
        fps = (counters.frames - self.frames0) / max(time.perf_counter() - self.t0, 1e-9)
        metrics = {
            **metrics,
            "fps": fps,
            "agent_fps": fps * self.cfg.env.n_agents,
            "frames": counters.frames,
            "updates": counters.updates,
            "worker_restarts": counters.worker_restarts,
            "elapsed_s": time.perf_counter() - self.t0,
        }
        for logger in self.loggers:
            for key, value in metrics.items():
                if value is not None and np.isfinite(value):
                    logger.log_scalar(key, float(value), step=counters.frames)
        ret = metrics.get("episode_return")
        if self.bar is not None:
            self.bar.n = counters.frames
            self.bar.set_postfix(fps=f"{fps:.0f}", ret="-" if ret is None else f"{ret:.2f}", refresh=False)
            self.bar.refresh()
        else:
            self.progress_line(counters, fps, ret)

    def progress_line(self, counters: Counters, fps: float, ret: float | None) -> None:
        now = time.perf_counter()
        last = counters.frames >= self.total_frames
        if self.last_line is not None and not last and now - self.last_line < PROGRESS_EVERY_S:
            return
        self.last_line = now
        print(
            f"{self.cfg.algo.name} {env_name(self.cfg)}: {counters.frames}/{self.total_frames} frames "
            f"({100 * counters.frames / max(self.total_frames, 1):.0f}%), iteration {counters.iterations}, "
            f"{fps:.0f} fps, return {'-' if ret is None else f'{ret:.2f}'}, episodes {counters.episodes}, "
            f"updates {counters.updates}, {now - self.t0:.0f} s",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        for logger in self.loggers:
            if type(logger).__name__ == "WandbLogger":
                logger.experiment.finish()


def env_name(cfg: DictConfig) -> str:
    """The scenario's name, or for a user's env (env.factory) its module and function."""
    factory = cfg.env.get("factory")
    return str(factory).replace(":", ".") if factory else Path(str(cfg.scenario.name)).stem


def start_run(cfg: DictConfig, initial_frames: int = 0) -> Run:
    """Create the run folder; record the resolved config, marl_drive's version and installation,
    the git revision (a checkout) and package versions."""
    if cfg.run_dir:
        directory = Path(cfg.run_dir)
    else:
        directory = Path("runs") / f"{cfg.algo.name}-{env_name(cfg)}-{time.strftime('%Y%m%d-%H%M%S')}"
    directory.mkdir(parents=True, exist_ok=True)
    if cfg.resume:
        tidy_for_resume(directory, initial_frames)
    (directory / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    provenance = {
        "marl_drive": installation(),
        "git": git_revision(),
        "packages": package_versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "argv": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    (directory / "provenance.json").write_text(json.dumps(provenance, indent=2))
    loggers = []
    config = {**to_dict(cfg), "provenance": provenance}
    if cfg.logger.csv:
        from torchrl.record.loggers.csv import CSVLogger

        loggers.append(CSVLogger(exp_name="csv", log_dir=str(directory)))
    if cfg.logger.wandb:
        os.environ.setdefault("WANDB_SILENT", "true")
        from torchrl.record.loggers.wandb import WandbLogger

        # resume="allow" (WandbLogger's default) with the saved id: a resumed run continues the same wandb run
        loggers.append(
            WandbLogger(
                exp_name=directory.name,
                offline=True,
                save_dir=str(directory),
                project=cfg.logger.project,
                config=config,
                id=wandb_run_id(cfg, directory),
            )
        )
    return Run(cfg, directory, loggers, cfg.collector.total_frames, initial_frames)


WANDB_ID_FILE = "wandb_run_id"


def wandb_run_id(cfg: DictConfig, directory: Path) -> str:
    """The wandb run id of this run folder: the one saved by the run being resumed (in this
    folder, or in the resumed checkpoint's run folder), else a new one; saved in `directory`."""
    from .checkpoints import find_checkpoint

    candidates = [directory / WANDB_ID_FILE]
    if cfg.resume:
        candidates.append(find_checkpoint(cfg.resume).parent.parent / WANDB_ID_FILE)
    found = [p.read_text().strip() for p in candidates if p.is_file() and p.read_text().strip()]
    run_id = found[0] if cfg.resume and found else secrets.token_hex(4)  # wandb ids: 8 of [0-9a-z]
    tmp = directory / (WANDB_ID_FILE + ".tmp")
    tmp.write_text(run_id)
    os.replace(tmp, directory / WANDB_ID_FILE)
    return run_id


def tidy_for_resume(directory: Path, frames: int) -> None:
    """Before a resumed run logs into `directory`: remove checkpoint files a killed run left
    half-written (*.tmp), and cut each CSV log back to the rows of the resumed checkpoint
    (step <= its frames). Rows logged after that checkpoint belong to iterations the
    resumed run does again; a line cut short by the kill is dropped too."""
    for tmp in (directory / "checkpoints").glob("*.tmp"):
        tmp.unlink(missing_ok=True)
    for csv in (directory / "csv" / "scalars").glob("*.csv"):
        kept = []
        for line in csv.read_text().splitlines():
            parts = line.split(",")
            try:
                step, _ = int(parts[0]), float(parts[1])
            except (ValueError, IndexError):
                continue
            if len(parts) == 2 and step <= frames:
                kept.append(line + "\n")
        tmp = csv.with_suffix(".csv.tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, csv)


def git_revision() -> dict:
    """The git revision of the source tree marl_drive runs from, if it runs from a checkout of
    its own repository (a clone, an editable install); else revision None. A wheel installed
    into a venv that happens to lie inside some git work tree does not report that tree."""
    src = Path(__file__).resolve().parents[2]
    if not (src / "pyproject.toml").is_file():
        return {"revision": None, "dirty": None}
    try:
        top = subprocess.run(
            ["git", "rev-parse", "--show-toplevel"], cwd=src, capture_output=True, text=True, timeout=10
        )
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != src:
            return {"revision": None, "dirty": None}
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=src, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=src,
            capture_output=True,
            text=True,
            timeout=10,
        )
        if rev.returncode == 0:
            return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"revision": None, "dirty": None}


def installation() -> dict:
    """Which marl_drive ran: its version and folder, and how it is installed ("wheel",
    "editable", or "source" when it is imported from a tree pip does not know about)."""
    from .. import __version__

    package = Path(__file__).resolve().parents[1]
    kind = "source"
    try:
        dist = metadata.distribution("marl_drive")
    except metadata.PackageNotFoundError:
        dist = None
    if dist is not None:
        direct = json.loads(dist.read_text("direct_url.json") or "{}")  # PEP 610, written by pip
        if direct.get("dir_info", {}).get("editable"):
            if Path(direct.get("url", "").removeprefix("file://")).resolve() == package.parent:
                kind = "editable"
        elif Path(str(dist.locate_file("marl_drive/__init__.py"))).resolve() == package / "__init__.py":
            kind = "wheel"
    return {"version": __version__, "path": str(package), "kind": kind}


def package_versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
