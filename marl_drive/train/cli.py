"""`marl-drive train ...` and `marl-drive eval ...` (key=value arguments).

    marl-drive train algo=ppo scenario=merge env.n_agents=4 collector.total_frames=200000
    marl-drive eval checkpoint=runs/ppo-merge-.../checkpoints episodes=10
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import ConfigError, compose


def train_from_config(cfg: DictConfig) -> dict:
    """Run the algorithm `cfg.algo.name` selects; returns its final metrics and run folder."""
    import importlib

    return importlib.import_module(f"marl_drive.train.{cfg.algo.name}").main(cfg)


def train(argv=(), algo: str | None = None) -> int:
    """`marl-drive train key=value ...`; `algo` fixes the algorithm (the per-algorithm scripts)."""
    try:
        cfg = compose(argv, algo=algo)
        result = train_from_config(cfg)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"{'marl-drive train' if algo is None else 'marl_drive.train.' + algo}: error: {exc}", file=sys.stderr)
        return 2
    print(f"done: {result['counters'].frames} frames, run folder {result['run_dir']}")
    return 0


@dataclass
class EvalConfig:
    checkpoint: str = "???"  # a checkpoint file or a run folder (its latest checkpoint)
    episodes: int = 5
    seed: Optional[int] = None  # default: the training seed + 10000
    video: bool = True  # a GIF of the first episode, if the env can render
    out: Optional[str] = None  # default: <run folder>/eval.json


def _eval_config(argv) -> EvalConfig:
    items = {}
    for arg in argv:
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r} is not key=value (e.g. checkpoint=PATH episodes=10)")
        key, value = arg.split("=", 1)
        items[key] = value
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(EvalConfig), OmegaConf.from_dotlist([f"{k}={v}" for k, v in items.items()]))
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad eval arguments: {str(exc).splitlines()[0]}") from None
    if OmegaConf.is_missing(cfg, "checkpoint"):
        raise ConfigError("give checkpoint=PATH (a .pt file or a run folder)")
    if cfg.episodes < 1:
        raise ConfigError(f"episodes={cfg.episodes}: must be at least 1")
    return OmegaConf.to_object(cfg)


def evaluate_checkpoint(args: EvalConfig) -> dict:
    from . import common

    state = common.load_checkpoint(args.checkpoint)  # missing -> FileNotFoundError before any SUMO
    cfg = OmegaConf.create(state["config"])
    run_dir = Path(state["path"]).parent.parent
    env = common.spec_env(cfg)
    try:
        policy = common.eval_policy(state, env)
        seed = args.seed if args.seed is not None else int(cfg.seed) + 10_000
        results, video = common.run_episodes(env, policy, args.episodes, seed=seed,
                                             video_path=run_dir / "eval_episode.gif" if args.video else None)
    finally:
        env.close()
    summary = {"checkpoint": state["path"], "algo": state["algo"], "frames": state["counters"]["frames"],
               **common.summarise(results), "results": results, "video": video}
    out = Path(args.out) if args.out else run_dir / "eval.json"
    out.write_text(json.dumps(summary, indent=2))
    summary["out"] = str(out)
    return summary


def evaluate(argv=()) -> int:
    try:
        args = _eval_config(argv)
        summary = evaluate_checkpoint(args)
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"marl-drive eval: error: {exc}", file=sys.stderr)
        return 2
    print(f"{summary['algo']} checkpoint {summary['checkpoint']} ({summary['frames']} frames), "
          f"{summary['episodes']} episodes")
    print(f"{'agent':>8} {'success':>8} {'collision':>9} {'off_road':>8} {'speed m/s':>9} {'progress m':>10} {'return':>8}")
    for name, row in [*summary["per_agent"].items(), ("all", summary["overall"])]:
        print(f"{name:>8} {row['success']:>8.2f} {row['collision']:>9.2f} {row['off_road']:>8.2f} "
              f"{row['mean_speed']:>9.2f} {row['route_progress']:>10.1f} {row['return']:>8.2f}")
    print(summary["video"] or "no video requested")
    print(f"written: {summary['out']}")
    return 0
