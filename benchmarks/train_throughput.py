"""Training throughput: frames/s and agent-frames/s of each algorithm, shared parameters,
with 1, 4 and 16 egos and one or two collector workers, on the loop.

A frame is one env step (it holds n_agents agent-steps). Each figure covers whole training
iterations (collection + updates) after the first, so start-up (worker processes, SUMO,
numba) is left out.

  python benchmarks/train_throughput.py [--algos dqn ppo sac] [--agents 1 4 16] [--workers 1 2]
      [--frames-per-batch 400] [--iterations 4] [--out FILE]
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

ALGO_ARGS = {
    "dqn": ["env.action=lane", "algo.buffer_size=5000"],
    "ppo": ["env.action=lane"],
    "sac": ["env.action=continuous", "algo.buffer_size=5000"],
}


def steady_fps(run_dir: Path) -> tuple[float, float]:
    """(frames/s, seconds) between the end of the first iteration and the end of the last."""
    read = lambda name: [(int(r[0]), float(r[1])) for r in csv.reader(open(run_dir / "csv" / "scalars" / f"{name}.csv"))]  # noqa: E731
    elapsed = read("elapsed_s")
    (f0, t0), (f1, t1) = elapsed[0], elapsed[-1]
    return (f1 - f0) / (t1 - t0), t1 - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["dqn", "ppo", "sac"])
    parser.add_argument("--agents", nargs="+", type=int, default=[1, 4, 16])
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--frames-per-batch", type=int, default=400)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "train_throughput.json"))
    args = parser.parse_args()

    from marl_drive.train import compose, train_from_config

    fpb = args.frames_per_batch
    rows = []
    print(f"{'algo':>5} {'agents':>6} {'workers':>7} {'frames/s':>9} {'agent-frames/s':>14} {'updates':>7}")
    for algo in args.algos:
        for n in args.agents:
            for workers in args.workers:
                with tempfile.TemporaryDirectory() as tmp:
                    cfg = compose([f"algo={algo}", "scenario=loop", f"env.n_agents={n}", "model.share_params=true",
                                   f"collector.workers={workers}", f"collector.frames_per_batch={fpb}",
                                   f"collector.total_frames={fpb * args.iterations}", "logger=csv",
                                   f"run_dir={tmp}/run", "checkpoint_every=1000", *ALGO_ARGS[algo],
                                   *([f"algo.warmup_frames={fpb}"] if algo != "ppo" else [])])
                    t = time.perf_counter()
                    result = train_from_config(cfg)
                    wall = time.perf_counter() - t
                    fps, seconds = steady_fps(Path(tmp) / "run")
                row = {"algo": algo, "agents": n, "workers": workers, "frames_per_s": fps,
                       "agent_frames_per_s": fps * n, "measured_s": seconds, "wall_s": wall,
                       "updates": result["counters"].updates}
                rows.append(row)
                print(f"{algo:>5} {n:>6} {workers:>7} {fps:>9.0f} {fps * n:>14.0f} {row['updates']:>7}", flush=True)
    out = {"scenario": "loop", "frames_per_batch": fpb, "iterations": args.iterations, "share_params": True,
           "machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
           "results": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
