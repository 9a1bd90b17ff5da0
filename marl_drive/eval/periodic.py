"""Evaluation during training (`eval.every=K`): every K iterations the iteration's
checkpoint is evaluated in a separate process (its own SUMO: libsumo holds
one simulation per process), while training goes on: the policy's most likely actions, or
with `eval.deterministic=false` actions drawn from it (seeded per episode, as `marl-drive eval
deterministic=false`).

The evaluation writes `<run>/eval/iter_NNNNNN/eval.json` (success, collision and off-road
rates, return, ... as `marl-drive eval`), a video of its first episode (`episode.gif`, the
camera following the egos) and, with `eval.record=true`, the episodes' recordings. When it
has finished, the training process logs its rates as `eval/<metric>` to its loggers (CSV,
wandb offline) at the checkpoint's frame count, and the video as `eval/video` (wandb.Video).
The training loop never waits for an evaluation, except at the very end for the last one
still running; an evaluation due while the previous one still runs is skipped (and said so).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import sys
from pathlib import Path

LOGGED = ("success", "collision", "off_road", "mean_speed", "route_completion", "return")


def evaluate_checkpoint(
    checkpoint: str, out_dir: str, episodes: int, seed: int, video: bool, record: bool, deterministic: bool = True
) -> None:
    """In the evaluation process: evaluate `checkpoint` (then remove it: it is this
    evaluation's own link to the file) and write `out_dir`/eval.json."""
    from omegaconf import OmegaConf

    from ..train import common

    out = Path(out_dir)
    state = common.load_checkpoint(checkpoint)
    Path(checkpoint).unlink()
    cfg = OmegaConf.create(state["config"])
    env = common.spec_env(cfg)
    try:
        if record:
            from ..replay import record as start_recording

            start_recording(env.core, out / "recordings")
        policy = common.eval_policy(state, env)
        results, note = common.run_episodes(
            env,
            policy,
            episodes,
            seed=seed,
            video_path=out / "episode.gif" if video else None,
            deterministic=deterministic,
        )
    finally:
        env.close()
    summary = {
        "iteration": state["counters"]["iterations"],
        "frames": state["counters"]["frames"],
        "seed": seed,
        "deterministic": deterministic,
        **common.summarise(results),
        "results": results,
        "video": note,
    }
    tmp = out / "eval.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out / "eval.json")


class PeriodicEval:
    """The evaluations of one training run (see the module docstring)."""

    def __init__(self, run, cfg):
        self.run, self.cfg = run, cfg
        self.folder = run.dir / "eval"
        self._ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked SUMO or torch threads
        self._running = None  # (process, out folder, frames)

    def start(self, checkpoint: Path, counters) -> None:
        """Evaluate `checkpoint` (the iteration's) in a new process, unless one still runs."""
        self.poll()
        if self._running is not None:
            print(
                f"evaluation of iteration {counters.iterations} skipped: the previous one still runs",
                file=sys.stderr,
                flush=True,
            )
            return
        out = self.folder / f"iter_{counters.iterations:06d}"
        out.mkdir(parents=True, exist_ok=True)
        own = out / "checkpoint.pt"  # a link of its own: checkpoint rotation may delete the original
        try:
            os.link(checkpoint, own)
        except OSError:
            shutil.copyfile(checkpoint, own)
        e = self.cfg.eval
        process = self._ctx.Process(
            target=evaluate_checkpoint,
            name=f"marl_drive-eval-{counters.iterations}",
            args=(
                str(own),
                str(out),
                int(e.episodes),
                int(self.cfg.seed) + 10_000,
                bool(e.video),
                bool(e.record),
                bool(e.deterministic),
            ),
            daemon=True,
        )
        process.start()
        self._running = (process, out, counters.frames)

    def poll(self, wait: bool = False) -> None:
        """Log the running evaluation if it has finished (`wait`: wait for it first)."""
        if self._running is None:
            return
        process, out, frames = self._running
        if wait:
            process.join()
        if process.is_alive():
            return
        process.join()
        self._running = None
        result = out / "eval.json"
        if process.exitcode != 0 or not result.is_file():
            print(
                f"evaluation in {out} failed (exit code {process.exitcode}); training goes on",
                file=sys.stderr,
                flush=True,
            )
            return
        self._log(json.loads(result.read_text()), out, frames)

    def _log(self, summary: dict, out: Path, frames: int) -> None:
        overall = summary["overall"]
        video = out / "episode.gif"
        for logger in self.run.loggers:
            for key in LOGGED:
                if overall.get(key) is not None:
                    logger.log_scalar(f"eval/{key}", float(overall[key]), step=frames)
            if video.is_file() and type(logger).__name__ == "WandbLogger":
                import wandb

                logger.experiment.log({"eval/video": wandb.Video(str(video), format="gif"), "frames": frames})
        shown = ", ".join(f"{k} {overall[k]:.2f}" for k in LOGGED if overall.get(k) is not None)
        print(f"evaluation at {frames} frames: {shown} ({out})", file=sys.stderr, flush=True)


def periodic_eval(run, cfg) -> PeriodicEval:
    """The run's evaluator, made on first use."""
    evaluator = getattr(run, "evaluator", None)
    if evaluator is None:
        evaluator = run.evaluator = PeriodicEval(run, cfg)
    return evaluator
