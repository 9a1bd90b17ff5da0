"""Training memory: resident set size (VmRSS) of the learner and of its collector workers
(child processes, read from /proc/<pid>/status) after every iteration of a small PPO run on
the loop. A leak shows as a positive slope after the first iterations (start-up: SUMO,
numba, first allocations), so the slope is fitted over the second half.

  python benchmarks/train_memory.py [--iterations 200] [--workers 2] [--agents 2]
      [--frames-per-batch 16] [--out benchmarks/results/train_memory.json]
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


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    """Direct children of `pid` except multiprocessing's resource tracker."""
    out = []
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            status = Path(f"/proc/{d}/status").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except OSError:
            continue
        ppid = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("PPid:"))
        if ppid == pid and b"resource_tracker" not in cmd:
            out.append(int(d))
    return sorted(out)


def slope(ys: list[float]) -> float:
    """Least-squares MiB per iteration."""
    import numpy as np

    if len(ys) < 2:
        return 0.0
    return float(np.polyfit(np.arange(len(ys)), np.asarray(ys, float), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--agents", type=int, default=2)
    ap.add_argument("--frames-per-batch", type=int, default=16)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "train_memory.json"))
    args = ap.parse_args()

    from marl_drive.train import common, compose, train_from_config

    samples = []  # per iteration: learner MiB, {worker pid: MiB}
    end_iteration = common.end_iteration
    t0 = time.perf_counter()

    def sampling_end_iteration(run, cfg, counters, state):
        workers = {pid: rss_mib(pid) for pid in children(os.getpid())}
        samples.append(
            {
                "iteration": counters.iterations,
                "learner_mib": rss_mib(os.getpid()),
                "workers_mib": {str(k): v for k, v in workers.items() if v is not None},
                "elapsed_s": time.perf_counter() - t0,
            }
        )
        return end_iteration(run, cfg, counters, state)

    common.end_iteration = sampling_end_iteration
    fpb = args.frames_per_batch * args.workers
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose(
            [
                "algo=ppo",
                "scenario=loop",
                f"env.n_agents={args.agents}",
                "model=small",
                "logger=csv",
                "algo.minibatch_size=8",
                "algo.epochs=1",
                f"collector.workers={args.workers}",
                f"collector.frames_per_batch={fpb}",
                f"collector.total_frames={fpb * args.iterations}",
                "checkpoint_every=50",
                f"run_dir={tmp}/run",
            ]
        )
        train_from_config(cfg)
    common.end_iteration = end_iteration

    learner = [s["learner_mib"] for s in samples]
    workers = [sum(s["workers_mib"].values()) for s in samples]
    half = len(samples) // 2
    result = {
        "config": {
            "algo": "ppo",
            "scenario": "loop",
            "n_agents": args.agents,
            "workers": args.workers,
            "frames_per_batch": fpb,
            "iterations": len(samples),
        },
        "learner": {
            "first_mib": learner[0],
            "last_mib": learner[-1],
            "max_mib": max(learner),
            "slope_mib_per_iter_all": slope(learner),
            "slope_mib_per_iter_second_half": slope(learner[half:]),
        },
        "workers_total": {
            "first_mib": workers[0],
            "last_mib": workers[-1],
            "max_mib": max(workers),
            "slope_mib_per_iter_all": slope(workers),
            "slope_mib_per_iter_second_half": slope(workers[half:]),
        },
        "worker_pids_seen": sorted({p for s in samples for p in s["workers_mib"]}),
        "wall_s": time.perf_counter() - t0,
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "samples": samples,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    for who in ("learner", "workers_total"):
        r = result[who]
        print(
            f"{who:14s} first {r['first_mib']:7.1f} MiB  last {r['last_mib']:7.1f} MiB  max {r['max_mib']:7.1f} MiB  "
            f"slope {r['slope_mib_per_iter_all']:+.4f} MiB/iter "
            f"(second half {r['slope_mib_per_iter_second_half']:+.4f})"
        )
    print(f"{len(samples)} iterations in {result['wall_s']:.0f} s -> {out}")


if __name__ == "__main__":
    main()
