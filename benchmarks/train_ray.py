"""Collection on Ray against local worker processes: frames/s of PPO training on the loop
with 1 and 2 collection workers, `collector.backend=local` (worker processes;
the learner collects itself only with collector.isolate=false) and `collector.backend=ray`
(one Ray actor per worker, on a local Ray instance, or on the cluster given by --address).

Each figure covers whole training iterations (collection + update) after the first, so
start-up (worker processes, Ray actors, SUMO) is left out; it is reported apart.

  python benchmarks/train_ray.py [--workers 1 2] [--backends local ray] [--agents 4]
      [--frames-per-batch 400] [--iterations 5] [--address HOST:PORT] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from train_throughput import steady_fps  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--backends", nargs="+", default=["local", "ray"])
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--frames-per-batch", type=int, default=400)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--address", default=None, help="a Ray cluster to join (default: a local Ray instance)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "train_ray.json"))
    args = parser.parse_args()

    from marl_drive.train import compose, train_from_config

    fpb, rows = args.frames_per_batch, []
    print(f"{'backend':>7} {'workers':>7} {'frames/s':>9} {'agent-frames/s':>14} {'start-up s':>10} {'wall s':>7}")
    for backend in args.backends:
        for workers in args.workers:
            ray_args = (
                [
                    "collector.backend=ray",
                    "ray.num_cpus_per_worker=1",
                    *([f"ray.address={args.address}"] if args.address else []),
                ]
                if backend == "ray"
                else []
            )
            with tempfile.TemporaryDirectory() as tmp:
                cfg = compose(
                    [
                        "algo=ppo",
                        "scenario=loop",
                        f"env.n_agents={args.agents}",
                        "model.share_params=true",
                        f"collector.workers={workers}",
                        f"collector.frames_per_batch={fpb}",
                        f"collector.total_frames={fpb * args.iterations}",
                        "logger=csv",
                        f"run_dir={tmp}/run",
                        "checkpoint_every=1000",
                        *ray_args,
                    ]
                )
                t = time.perf_counter()
                train_from_config(cfg)
                wall = time.perf_counter() - t
                fps, seconds = steady_fps(Path(tmp) / "run")
            startup = wall - seconds
            rows.append(
                {
                    "backend": backend,
                    "workers": workers,
                    "frames_per_s": fps,
                    "agent_frames_per_s": fps * args.agents,
                    "measured_s": seconds,
                    "startup_s": startup,
                    "wall_s": wall,
                }
            )
            print(
                f"{backend:>7} {workers:>7} {fps:>9.0f} {fps * args.agents:>14.0f} {startup:>10.1f} {wall:>7.1f}",
                flush=True,
            )
    out = {
        "scenario": "loop",
        "algo": "ppo",
        "agents": args.agents,
        "frames_per_batch": fpb,
        "iterations": args.iterations,
        "ray_address": args.address,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "results": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
