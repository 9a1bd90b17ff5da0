"""Step cost with zoo-driven vehicles in bubbles, on the loop.

One ego drives the loop (keep_lane); dense background traffic (`--density` vehicles per
lane-km) flows through a bubble covering the part of the ring with x > -40 m (a polygon with
a 10 m airlock), whose capacity is the number of zoo-driven vehicles asked for (0 = no
bubble, the same traffic). The bubble's agent is keep_lane-v0, one batched act() per step
for all its vehicles. For each count it reports the wall time of `core.step` (the array
API) per env step, the part spent inside SUMO's own steps, the env's own time (the rest:
bubble bookkeeping, the social vehicles' readings, observations, the agent's act and their
commands included) and how many vehicles the agent drove on average. The counts take turns,
round after round, and each figure is the best of ROUNDS rounds (a noisy shared machine
hits every count alike).

SMARTS' figure for comparison: 50 zoo agents ~416 ms per step on a 2-core machine.

  python benchmarks/bubbles.py [--driven 0 10 50] [--steps 500] [--action lane] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import marl_drive  # noqa: E402
from marl_drive.policies import make_policy  # noqa: E402

ROUNDS = 3
ZONE = [[-40.0, -130.0], [130.0, -130.0], [130.0, 130.0], [-40.0, 130.0]]  # x > -40: ~63 % of the ring


def make(driven: int, action: str, density: float):
    bubbles = (
        [{"zone": {"polygon": ZONE}, "airlock": 10.0, "agent": "keep_lane-v0", "capacity": driven}] if driven else []
    )
    return marl_drive.make_env(
        "loop", seed=0, action=action, density=density, safety="on", episode_steps=100000, bubbles=bubbles
    )


def bench(env, steps: int, warmup: int) -> dict:
    core = env.core
    policy = make_policy("keep_lane", env)
    obs, _ = env.reset(seed=0)
    for _ in range(warmup):  # traffic spreads out and the bubble fills
        obs, *_ = env.step(policy(obs))
    elapsed, sumo, driven = 0.0, 0.0, 0
    for _ in range(steps):
        actions = policy(obs)
        array = np.array([actions["ego_0"]])
        before = core.sim.sumo_seconds
        t = time.perf_counter()
        step = core.step(array)
        elapsed += time.perf_counter() - t
        sumo += core.sim.sumo_seconds - before
        obs = {
            "ego_0": {
                k: (v[0] if not isinstance(v, dict) else {kk: vv[0] for kk, vv in v.items()})
                for k, v in step.obs.items()
            }
        }
        driven += core.social_stats().get("driven", 0) if core.social else 0
        if not core.alive.any():
            raise RuntimeError("the ego finished during the benchmark; raise episode_steps")
    n_vehicles = len(core.sim.read_table().ids)
    return {
        "ms_per_step": elapsed / steps * 1e3,
        "sumo_ms_per_step": sumo / steps * 1e3,
        "env_ms_per_step": (elapsed - sumo) / steps * 1e3,
        "mean_driven": driven / steps,
        "vehicles": n_vehicles,
        "stats": {k: v for k, v in core.social_stats().items() if k not in ("vehicles", "events")},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--driven", type=int, nargs="+", default=[0, 10, 50])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--warmup", type=int, default=300)
    p.add_argument("--action", default="lane", choices=("lane", "continuous"))
    p.add_argument("--density", type=float, default=80.0, help="background vehicles per lane-km")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bubbles.json"))
    args = p.parse_args(argv)
    best: dict[int, dict] = {}
    for _ in range(ROUNDS):
        for n in args.driven:
            env = make(n, args.action, args.density)
            try:
                r = bench(env, args.steps, args.warmup)
            finally:
                env.close()
            if n not in best or r["ms_per_step"] < best[n]["ms_per_step"]:
                best[n] = r
    rows = [{"capacity": n, **best[n]} for n in args.driven]
    print(
        f"loop, 1 ego, density {args.density:g}/lane-km, {args.action} actions, best of {ROUNDS} x {args.steps} steps"
    )
    print(f"{'capacity':>8} {'driven':>7} {'vehicles':>8} {'ms/step':>8} {'sumo ms':>8} {'env ms':>7} {'captured':>8}")
    for r in rows:
        print(
            f"{r['capacity']:>8} {r['mean_driven']:>7.1f} {r['vehicles']:>8} {r['ms_per_step']:>8.2f} "
            f"{r['sumo_ms_per_step']:>8.2f} {r['env_ms_per_step']:>7.2f} {r['stats'].get('captured', 0):>8}"
        )
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(
            {
                "scenario": "loop",
                "action": args.action,
                "density": args.density,
                "steps": args.steps,
                "rounds": ROUNDS,
                "machine": platform.machine(),
                "cpus": os.cpu_count(),
                "python": platform.python_version(),
                "smarts_ms_per_step_50_zoo": 416,
                "results": rows,
            },
            f,
            indent=2,
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
