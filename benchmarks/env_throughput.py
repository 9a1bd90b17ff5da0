"""Environment throughput on the loop: env steps/s against raw libsumo on the same roads.

For each ego count N it measures, in one process and one run:
  raw         the floor: SUMO's own step plus reading position, speed and angle of every
              vehicle with libsumo getters, same network, routes and egos (SUMO drives them);
  core        the array API (`env.core.step`, what the TorchRL view uses), random lane
              actions, vector observations (ego, neighbors, waypoints, events);
  pz          the PettingZoo ParallelEnv (per-agent dicts), random lane actions;
  continuous  the array API with continuous actions (the scripted keep_lane policy, whose
              own time is not counted), vector observations;
  images      the array API, random lane actions, vector observations plus a 64x64
              occupancy grid (and drivable area) and a 64x64 top-down RGB image;
  reset       `env.reset()` wall time.
Only the step calls are timed (actions are drawn outside). The modes take turns, round
after round, and each figure is the best of ROUNDS rounds, so slow phases of a noisy
machine hit every mode alike. `overhead us` is the env's own time per step: its step time
less the time spent inside SUMO's simulation steps (which random lane changes make dearer
than the raw run's SUMO-driven egos).

  python benchmarks/env_throughput.py [--agents 1 4 16] [--steps 2000] [--out FILE]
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
from libsumo import _libsumo  # noqa: E402

import marl_drive  # noqa: E402
from marl_drive.envs.config import IMAGE_KINDS, VECTOR_KINDS  # noqa: E402
from marl_drive.envs.core.sim import SUMO_BINARY  # noqa: E402
from marl_drive.scenarios import EGO_TYPE  # noqa: E402


def _warm(env, seed: int) -> None:
    space = env.action_space(env.possible_agents[0])
    idle = 0 if space.shape == () else np.zeros(space.shape, space.dtype)  # keep lane / coast
    env.reset(seed=seed)
    for _ in range(200):  # let the background traffic spread out
        if not env.agents:
            env.reset(seed=seed)
        env.step({a: idle for a in env.agents})


ROUNDS = 3  # each figure is the best of this many rounds (modes take turns), to damp noise


def bench_core(env, steps: int, choose) -> tuple[float, float, float]:
    """(steps/s, agent-steps/s, overhead us/step) of the array API; `choose(obs)` gives each
    step's actions."""
    core = env.core
    _warm(env, 1)
    agent_steps, elapsed = 0, 0.0
    sumo_before = core.sim.sumo_seconds
    obs = core.step(choose(None)).obs if core.alive.any() else core.reset().obs
    for i in range(steps):
        if not core.alive.any():  # episode over: resets are timed separately
            obs = core.reset().obs
        actions = choose(obs)
        agent_steps += int(core.alive.sum())
        t = time.perf_counter()
        obs = core.step(actions).obs
        elapsed += time.perf_counter() - t
    overhead = (elapsed - (core.sim.sumo_seconds - sumo_before)) / steps * 1e6
    return steps / elapsed, agent_steps / elapsed, overhead


def random_lane(n: int, rng):
    return lambda obs: rng.integers(0, 4, n)


def keep_lane_continuous(env):
    """The scripted pure-pursuit policy on the core's arrays (slot order)."""
    from marl_drive.envs.spaces import split_agents
    from marl_drive.policies import make_policy

    policy, ids = make_policy("keep_lane", env), env.core.agent_ids
    idle = np.zeros((env.core.n, 3))

    def choose(obs):
        if obs is None:
            return idle
        actions = policy(dict(zip(ids, split_agents(obs))))
        return np.stack([actions[a] for a in ids])
    return choose


def bench_pettingzoo(env, steps: int, rng) -> tuple[float, float]:
    """(steps/s, agent-steps/s) of the PettingZoo view, per-agent dicts in and out."""
    _warm(env, 2)
    acts = rng.integers(0, 4, (steps, len(env.possible_agents))).tolist()
    agent_steps, elapsed = 0, 0.0
    t = time.perf_counter()
    for i in range(steps):
        if not env.agents:
            elapsed += time.perf_counter() - t
            env.reset()
            t = time.perf_counter()
        agent_steps += len(env.agents)
        row = acts[i]
        env.step({a: row[j] for j, a in enumerate(env.possible_agents) if a in env.agents})
    elapsed += time.perf_counter() - t
    return steps / elapsed, agent_steps / elapsed


def bench_reset(env, n: int = 30) -> float:
    times = []
    for i in range(n):
        t = time.perf_counter()
        env.reset(seed=100 + i)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_raw(core, steps: int) -> tuple[float, float]:
    """Raw libsumo on the same inputs: step + read pos/speed/angle of all vehicles, with the
    same compiled getters the core uses. Returns (steps/s, mean vehicle count)."""
    core.close()
    args = core._sumo_args() + ["--seed", "1"]
    episode = core.built.episode_steps

    def load_episode(first: bool) -> None:  # same start as an env episode, untimed
        libsumo.start([SUMO_BINARY] + args) if first else libsumo.load(args)
        for vid, m in zip(core.agent_ids, core.built.missions):
            libsumo.route.add(vid + "_r", list(m.route))
            libsumo.vehicle.add(vid, vid + "_r", typeID=EGO_TYPE, depart="now", departLane=str(m.start_lane),
                                departPos=str(m.start_pos), departSpeed=str(m.start_speed))
        for _ in range(200):
            libsumo.simulationStep()

    load_episode(first=True)
    try:
        step, ids_of = _libsumo.simulation_step, _libsumo.vehicle_getIDList
        pos, speed, angle = _libsumo.vehicle_getPosition, _libsumo.vehicle_getSpeed, _libsumo.vehicle_getAngle
        n_vehicles, t_episode, elapsed = [], 200, 0.0
        t = time.perf_counter()
        for _ in range(steps):
            if t_episode >= episode:  # like the env: a new episode every episode_steps
                elapsed += time.perf_counter() - t
                load_episode(first=False)
                t_episode = 200
                t = time.perf_counter()
            step(0.0)
            ids = ids_of()
            k = len(ids)
            np.fromiter(chain.from_iterable(map(pos, ids)), float, 2 * k)
            np.fromiter(map(speed, ids), float, k)
            np.fromiter(map(angle, ids), float, k)
            n_vehicles.append(k)
            t_episode += 1
        elapsed += time.perf_counter() - t
    finally:
        libsumo.close()
    return steps / elapsed, float(np.mean(n_vehicles))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="loop")
    p.add_argument("--agents", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--safety", default="on", help="ego safety level (on keeps episodes running)")
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "env_throughput.json"))
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.agents:
        best: dict = {}

        def keep(mode, value):  # the best round of each mode (steps/s first)
            best[mode] = max(best.get(mode, value), value)

        for round_ in range(ROUNDS):
            env = marl_drive.make_env(args.scenario, n_agents=n, seed=0, safety=args.safety)
            keep("raw", bench_raw(env.core, args.steps))  # closes the env's simulation
            keep("core", bench_core(env, args.steps, random_lane(n, rng)))
            keep("pz", bench_pettingzoo(env, args.steps, rng))
            if round_ == 0:
                reset_s = bench_reset(env)
            env.close()
            env = marl_drive.make_env(args.scenario, n_agents=n, seed=0, safety=args.safety, action="continuous")
            keep("cont", bench_core(env, args.steps, keep_lane_continuous(env)))
            env.close()
            env = marl_drive.make_env(args.scenario, n_agents=n, seed=0, safety=args.safety,
                                      observations=VECTOR_KINDS + IMAGE_KINDS)
            keep("img", bench_core(env, args.steps, random_lane(n, rng)))
            env.close()
        (raw, vehicles), (core, core_agents, core_over) = best["raw"], best["core"]
        (pz, pz_agents), (cont, _, cont_over), (img, _, img_over) = best["pz"], best["cont"], best["img"]
        row = {
            "agents": n,
            "vehicles": round(vehicles, 1),
            "raw_steps_per_s": raw,
            "core_steps_per_s": core,
            "core_agent_steps_per_s": core_agents,
            "core_overhead_us": core_over,
            "pettingzoo_steps_per_s": pz,
            "pettingzoo_agent_steps_per_s": pz_agents,
            "continuous_steps_per_s": cont,
            "continuous_overhead_us": cont_over,
            "images_steps_per_s": img,
            "images_overhead_us": img_over,
            "core_cost_vs_raw": raw / core,
            "pettingzoo_cost_vs_raw": raw / pz,
            "continuous_cost_vs_lane": core / cont,
            "image_ms_per_agent_step": (1.0 / img - 1.0 / core) * 1e3 / n,
            "reset_ms": reset_s * 1e3,
        }
        rows.append(row)
    print(f"{'egos':>4} {'vehicles':>8} {'raw/s':>7} {'core/s':>7} {'core agent-st/s':>15} {'pz/s':>7} "
          f"{'pz agent-st/s':>13} {'core/raw':>8} {'pz/raw':>6} {'cont/s':>7} {'cont cost':>9} "
          f"{'img/s':>6} {'img ms/agent':>12} {'overhead us':>11} {'reset ms':>8}")
    for r in rows:
        print(f"{r['agents']:>4} {r['vehicles']:>8.1f} {r['raw_steps_per_s']:>7.0f} {r['core_steps_per_s']:>7.0f} "
              f"{r['core_agent_steps_per_s']:>15.0f} {r['pettingzoo_steps_per_s']:>7.0f} "
              f"{r['pettingzoo_agent_steps_per_s']:>13.0f} {r['core_cost_vs_raw']:>8.2f} "
              f"{r['pettingzoo_cost_vs_raw']:>6.2f} {r['continuous_steps_per_s']:>7.0f} "
              f"{r['continuous_cost_vs_lane']:>9.2f} {r['images_steps_per_s']:>6.0f} "
              f"{r['image_ms_per_agent_step']:>12.3f} {r['core_overhead_us']:>11.0f} {r['reset_ms']:>8.1f}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"scenario": args.scenario, "steps": args.steps, "machine": platform.machine(),
                   "cpus": os.cpu_count(), "python": platform.python_version(), "results": rows}, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
