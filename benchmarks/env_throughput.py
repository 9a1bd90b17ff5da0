"""Environment throughput on the loop: env steps/s against raw libsumo on the same roads.

For each ego count N it measures, in one process and one run:
  raw     the floor: SUMO's own step plus reading position, speed and angle of every
          vehicle with libsumo getters, same network, routes and egos (SUMO drives them);
  core    the array API (`env.core.step`, what the TorchRL view uses), random lane actions;
  pz      the PettingZoo ParallelEnv (per-agent dicts), random lane actions;
  reset   `env.reset()` wall time.

  python benchmarks/env_throughput.py [--agents 1 4 16] [--steps 3000] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from itertools import chain

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import libsumo  # noqa: E402

import marl_drive  # noqa: E402
from marl_drive.envs.core.sim import SUMO_BINARY  # noqa: E402
from marl_drive.scenarios import EGO_TYPE  # noqa: E402


def _warm(env, seed: int) -> None:
    env.reset(seed=seed)
    for _ in range(200):  # let the background traffic spread out
        if not env.agents:
            env.reset(seed=seed)
        env.step({a: 0 for a in env.agents})


def bench_core(env, steps: int, rng) -> tuple[float, int, int]:
    core = env.core
    _warm(env, 1)
    n = core.n
    acts = rng.integers(0, 4, (steps, n))
    agent_steps = 0
    resets = 0
    elapsed = 0.0
    t = time.perf_counter()
    for i in range(steps):
        if not core.alive.any():
            elapsed += time.perf_counter() - t
            core.reset()
            resets += 1
            t = time.perf_counter()
        agent_steps += int(core.alive.sum())
        core.step(acts[i])
    elapsed += time.perf_counter() - t
    return elapsed, agent_steps, resets


def bench_pettingzoo(env, steps: int, rng) -> tuple[float, int]:
    _warm(env, 2)
    acts = rng.integers(0, 4, (steps, len(env.possible_agents)))
    agent_steps, elapsed = 0, 0.0
    t = time.perf_counter()
    for i in range(steps):
        if not env.agents:
            elapsed += time.perf_counter() - t
            env.reset()
            t = time.perf_counter()
        agent_steps += len(env.agents)
        env.step({a: int(acts[i, j]) for j, a in enumerate(env.possible_agents) if a in env.agents})
    elapsed += time.perf_counter() - t
    return elapsed, agent_steps


def bench_reset(env, n: int = 30) -> float:
    times = []
    for i in range(n):
        t = time.perf_counter()
        env.reset(seed=100 + i)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_raw(core, steps: int) -> tuple[float, float]:
    """Raw libsumo on the same inputs: step + read pos/speed/angle of all vehicles."""
    core.close()
    args = core._sumo_args() + ["--seed", "1"]
    libsumo.start([SUMO_BINARY] + args)
    try:
        for vid, m in zip(core.agent_ids, core.built.missions):
            libsumo.route.add(vid + "_r", list(m.route))
            libsumo.vehicle.add(vid, vid + "_r", typeID=EGO_TYPE, depart="now", departLane=str(m.start_lane),
                                departPos=str(m.start_pos), departSpeed=str(m.start_speed))
        for _ in range(200):
            libsumo.simulationStep()
        v = libsumo.vehicle
        n_vehicles = []
        t = time.perf_counter()
        for _ in range(steps):
            libsumo.simulationStep()
            ids = v.getIDList()
            k = len(ids)
            np.fromiter(chain.from_iterable(map(v.getPosition, ids)), float, 2 * k)
            np.fromiter(map(v.getSpeed, ids), float, k)
            np.fromiter(map(v.getAngle, ids), float, k)
            n_vehicles.append(k)
        elapsed = time.perf_counter() - t
    finally:
        libsumo.close()
    return elapsed, float(np.mean(n_vehicles))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="loop")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--safety", default="on", help="ego safety level (on keeps episodes running)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "env_throughput.json"))
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.agents:
        env = marl_drive.make_env(args.scenario, n_agents=n, seed=0, safety=args.safety)
        core_s, core_agent_steps, resets = bench_core(env, args.steps, rng)
        pz_s, pz_agent_steps = bench_pettingzoo(env, args.steps, rng)
        reset_s = bench_reset(env)
        raw_s, vehicles = bench_raw(env.core, args.steps)
        row = {
            "agents": n,
            "vehicles": round(vehicles, 1),
            "raw_steps_per_s": args.steps / raw_s,
            "core_steps_per_s": args.steps / core_s,
            "core_agent_steps_per_s": core_agent_steps / core_s,
            "pettingzoo_steps_per_s": args.steps / pz_s,
            "pettingzoo_agent_steps_per_s": pz_agent_steps / pz_s,
            "core_over_raw": raw_s / core_s,
            "step_cost_vs_raw": core_s / raw_s,
            "reset_ms": reset_s * 1e3,
            "episode_resets_during_run": resets,
        }
        rows.append(row)
        env.close()
    print(f"{'egos':>4} {'vehicles':>8} {'raw/s':>8} {'core/s':>8} {'agent-steps/s':>13} {'pz/s':>8} "
          f"{'core cost/raw':>13} {'reset ms':>8}")
    for r in rows:
        print(f"{r['agents']:>4} {r['vehicles']:>8.1f} {r['raw_steps_per_s']:>8.0f} {r['core_steps_per_s']:>8.0f} "
              f"{r['core_agent_steps_per_s']:>13.0f} {r['pettingzoo_steps_per_s']:>8.0f} "
              f"{r['step_cost_vs_raw']:>13.2f} {r['reset_ms']:>8.1f}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"scenario": args.scenario, "steps": args.steps, "machine": platform.machine(),
                   "cpus": os.cpu_count(), "python": platform.python_version(), "results": rows}, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
