"""Training throughput: frames/s and agent-frames/s of each algorithm with 1, 4 and 16 egos,
1 or 8 scenes per simulation, one or two collector workers, shared or independent
parameters, with and without prefetching (workers collecting the next batch while the learner
updates, `collector.prefetch`), on the loop; beside each, the env alone (the TorchRL view, random actions, the
same egos and scenes, one process): training's share of what the simulator delivers.

A frame is one step of one scene (it holds n_agents agent-steps). Each training figure
covers whole training iterations (collection + updates) after the first, so start-up (worker
processes, SUMO, numba) is left out.

  python benchmarks/train_throughput.py [--algos dqn ppo sac] [--agents 1 4 16] [--num-envs 1 8]
      [--workers 1 2] [--share true false] [--prefetch false true] [--frames-per-batch 800]
      [--iterations 4] [--out FILE]
"""

from __future__ import annotations

import argparse
import csv
import itertools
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

    def read(name):
        rows = csv.reader((run_dir / "csv" / "scalars" / f"{name}.csv").read_text().splitlines())
        return [(int(r[0]), float(r[1])) for r in rows]

    elapsed = read("elapsed_s")
    (f0, t0), (f1, t1) = elapsed[0], elapsed[-1]
    return (f1 - f0) / (t1 - t0), t1 - t0


def env_only(n: int, num_envs: int, action: str, steps: int = 400) -> float:
    """Agent-steps/s of the TorchRL view alone: random actions, step_and_maybe_reset."""
    import marl_drive

    env = marl_drive.make_torchrl_env("loop", n_agents=n, num_envs=num_envs, action=action, seed=0)
    try:
        td = env.reset()
        actions = [env.full_action_spec.rand() for _ in range(steps)]
        for a in actions[:50]:
            td.update(a)
            _, td = env.step_and_maybe_reset(td)
        live, t = 0, time.perf_counter()
        for a in actions:
            live += int(td.get(("agents", "mask")).sum())
            td.update(a)
            _, td = env.step_and_maybe_reset(td)
        return live / (time.perf_counter() - t)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["dqn", "ppo", "sac"])
    parser.add_argument("--agents", nargs="+", type=int, default=[1, 4, 16])
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--num-envs", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--share", nargs="+", default=["true", "false"], choices=["true", "false"])
    parser.add_argument("--prefetch", nargs="+", default=["false", "true"], choices=["true", "false"])
    parser.add_argument("--frames-per-batch", type=int, default=800)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "train_throughput.json"))
    args = parser.parse_args()

    from marl_drive.train import compose, train_from_config

    fpb = args.frames_per_batch
    rows, env_rate = [], {}
    print(
        f"{'algo':>5} {'agents':>6} {'scenes':>6} {'workers':>7} {'shared':>6} {'frames/s':>9} "
        f"{'prefetch':>8} {'agent-frames/s':>14} {'env-only':>9} {'share':>6} {'updates':>7}"
    )
    for algo in args.algos:
        action = "continuous" if algo == "sac" else "lane"
        for n in args.agents:
            for k in args.num_envs:
                if (n, k, action) not in env_rate:
                    env_rate[n, k, action] = env_only(n, k, action)
                for workers in args.workers:
                    for share, prefetch in itertools.product(args.share, args.prefetch):
                        with tempfile.TemporaryDirectory() as tmp:
                            cfg = compose(
                                [
                                    f"algo={algo}",
                                    "scenario=loop",
                                    f"env.n_agents={n}",
                                    f"env.num_envs={k}",
                                    f"model.share_params={share}",
                                    f"collector.workers={workers}",
                                    f"collector.prefetch={prefetch}",
                                    f"collector.frames_per_batch={fpb}",
                                    f"collector.total_frames={fpb * args.iterations}",
                                    "logger=csv",
                                    f"run_dir={tmp}/run",
                                    "checkpoint_every=1000",
                                    *ALGO_ARGS[algo],
                                    *([f"algo.warmup_frames={fpb}"] if algo != "ppo" else []),
                                ]
                            )
                            t = time.perf_counter()
                            result = train_from_config(cfg)
                            wall = time.perf_counter() - t
                            fps, seconds = steady_fps(Path(tmp) / "run")
                        alone = env_rate[n, k, action]
                        row = {
                            "algo": algo,
                            "agents": n,
                            "num_envs": k,
                            "workers": workers,
                            "share_params": share,
                            "prefetch": prefetch,
                            "frames_per_s": fps,
                            "agent_frames_per_s": fps * n,
                            "env_only_agent_steps_per_s": alone,
                            "share_of_env_only": fps * n / alone,
                            "measured_s": seconds,
                            "wall_s": wall,
                            "updates": result["counters"].updates,
                        }
                        rows.append(row)
                        print(
                            f"{algo:>5} {n:>6} {k:>6} {workers:>7} {share:>6} {fps:>9.0f} {prefetch:>8} "
                            f"{fps * n:>14.0f} {alone:>9.0f} {fps * n / alone:>6.2f} {row['updates']:>7}",
                            flush=True,
                        )
    out = {
        "scenario": "loop",
        "frames_per_batch": fpb,
        "iterations": args.iterations,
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
