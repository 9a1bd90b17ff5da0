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

With `--num-envs K [K ...]` it also runs the scenes section: K scenes (copies of the
network, each with its own traffic and N egos, N from --agents, 4 by default there) in ONE
SUMO simulation, the TorchRL view batched (K,) (`make_torchrl_env(..., num_envs=K)`).
K=1 (batched) is always run as the baseline. Per K, the modes take turns round after round
(every K in each round, so the speedups compare like with like), best of ROUNDS:
  torchrl     `env.step_and_maybe_reset` (what collectors call: finished scenes are
              restarted alone inside the timed calls), random actions drawn outside:
              env steps/s, agent-steps/s (live egos), scene-steps/s (K per env step);
              SUMO's own step time and the rest, per scene and step;
  raw         the floor as above, on the same K-scene network, routes and K*N egos;
  scene reset `core.reset_scenes([k])` wall time (median), one scene at a time, each
              followed by a step that must bring the scene's egos back;
  memory      resident memory after building + reset + 100 steps, in a fresh process per
              K: (rss(K) - rss(1)) / (K - 1) per extra scene.
It prints whether the targets hold (TorchRL agent-steps/s at K=8 >= 4x K=1, a scene reset
< 5 ms, < 20 MB per extra scene, and the PettingZoo view at 4 egos within 2x of raw) and
writes `results/env_scenes.json` (the egos section at the same N under "results", the
scenes under "scenes", the checks under "targets") instead of env_throughput.json.

  python benchmarks/env_throughput.py [--agents 1 4 16] [--steps 2000] [--out FILE]
  python benchmarks/env_throughput.py --num-envs 1 4 8 16 [--agents 4] [--scenes-only]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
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
    for _ in range(steps):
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
        actions = policy(dict(zip(ids, split_agents(obs), strict=True)))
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
        for vid, m in zip(core.agent_ids, core.built.missions, strict=True):
            libsumo.route.add(vid + "_r", list(m.route))
            libsumo.vehicle.add(
                vid,
                vid + "_r",
                typeID=EGO_TYPE,
                depart="now",
                departLane=str(m.start_lane),
                departPos=str(m.start_pos),
                departSpeed=str(m.start_speed),
            )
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


# -- scenes: K scenes in one simulation, the batched TorchRL view ------------------------
SCENE_WARM = 200  # untimed steps before each timed scenes run (traffic spreads out)
MEMORY_STEPS = 100  # steps before the memory probe reads its RSS
TARGET_SPEEDUP, TARGET_SPEEDUP_K = 4.0, 8  # TorchRL agent-steps/s at K=8 >= 4x K=1
TARGET_RESET_MS = 5.0  # one scene reset
TARGET_MB_PER_SCENE = 20.0  # resident memory per extra scene
TARGET_PZ_COST, TARGET_PZ_AGENTS = 2.0, 4  # PettingZoo view at 4 egos within 2x of raw


def make_scenes_env(args, n: int, k: int):
    return marl_drive.make_torchrl_env(args.scenario, n_agents=n, num_envs=k, seed=0, safety=args.safety)


def _random_actions(env):
    """One step's random actions of the batched view, as the core's flat (K*N, ...) array."""
    a = env.action_spec.rand()[("agents", "action")].numpy()
    return a.reshape((env.core.n,) + a.shape[2:])


def bench_torchrl(env, steps: int) -> tuple[float, float, float, float, float, int]:
    """The batched TorchRL view: (env steps/s, agent-steps/s, scene-steps/s, SUMO us per scene
    and step, the rest us per scene and step, scenes restarted in the timed run). Only the
    `step_and_maybe_reset` calls are timed; random actions are drawn before."""
    core, K = env.core, env.num_envs
    key = ("agents", "action")
    td = env.reset()  # a full restart (also after bench_raw closed the simulation)
    for _ in range(SCENE_WARM):
        td.set(key, env.action_spec.rand()[key])
        _, td = env.step_and_maybe_reset(td)
    actions = [env.action_spec.rand()[key] for _ in range(steps)]
    agent_steps, restarted, elapsed = 0, 0, 0.0
    sumo_before = core.sim.sumo_seconds
    for i in range(steps):
        td.set(key, actions[i])
        agent_steps += int(core.alive.sum())
        t = time.perf_counter()
        out, td = env.step_and_maybe_reset(td)
        elapsed += time.perf_counter() - t
        restarted += int(out[("next", "done")].sum())
    sumo = core.sim.sumo_seconds - sumo_before
    per_scene = 1e6 / (steps * K)
    return (
        steps / elapsed,
        agent_steps / elapsed,
        steps * K / elapsed,
        sumo * per_scene,
        (elapsed - sumo) * per_scene,
        restarted,
    )


def bench_scene_reset(env, n: int = 30, between: int = 5) -> tuple[float, int]:
    """Median wall time of `core.reset_scenes([k])` for one scene (k taking turns), `between`
    random steps before each; the step after each reset must bring the scene's egos in.
    Returns (median seconds, most steps any reset needed until its egos were all live)."""
    core = env.core
    if not core.sim.running:
        env.reset()
    times, join_steps = [], 0
    for i in range(n):
        k = i % core.num_envs
        for _ in range(between):
            if core.scene_over.any():  # untimed: keep every scene running
                core.reset_scenes(core.scene_over)
            core.step(_random_actions(env))
        t = time.perf_counter()
        core.reset_scenes([k])
        times.append(time.perf_counter() - t)
        slots = core.scene == k
        for j in range(1, 21):
            core.step(_random_actions(env))
            if core.alive[slots].all():
                join_steps = max(join_steps, j)
                break
        else:
            raise RuntimeError(f"scene {k}'s egos were not all live 20 steps after reset_scenes([{k}])")
    return float(np.median(times)), join_steps


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def memory_probe(args, n: int, k: int) -> None:
    """(Run in a fresh process.) Print the RSS after building + reset + MEMORY_STEPS steps."""
    import_mb = _rss_mb()
    env = make_scenes_env(args, n, k)
    key = ("agents", "action")
    td = env.reset()
    for _ in range(MEMORY_STEPS):
        td.set(key, env.action_spec.rand()[key])
        _, td = env.step_and_maybe_reset(td)
    gc.collect()
    rss = _rss_mb()
    env.close()
    print(json.dumps({"num_envs": k, "agents": n, "rss_mb": rss, "import_rss_mb": import_mb}))


def measure_memory(args, n: int, k: int) -> dict:
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--memory-probe",
        str(k),
        "--agents",
        str(n),
        "--scenario",
        args.scenario,
        "--safety",
        args.safety,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        raise RuntimeError(f"memory probe for K={k} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def run_scenes(args, n: int) -> list[dict]:
    """The scenes section for N egos per scene: one row per K (K=1 first)."""
    ks = sorted(set(args.num_envs) | {1})
    envs = {k: make_scenes_env(args, n, k) for k in ks}  # SUMO starts at each one's first reset
    best: dict = {}

    def keep(mode, value, lower=False):  # the best round of each mode (first value decides)
        old = best.get(mode, value)
        best[mode] = min(old, value) if lower else max(old, value)

    try:
        for _ in range(ROUNDS):
            for k in ks:  # every K in each round: a slow phase hits all K alike
                env = envs[k]
                keep(("raw", k), bench_raw(env.core, args.steps))  # closes the env's simulation
                keep(("torchrl", k), bench_torchrl(env, args.steps))
                keep(("reset", k), bench_scene_reset(env), lower=True)
                env.core.close()  # one libsumo simulation per process: the next K starts its own
    finally:
        for env in envs.values():
            env.close()
    memory = {k: measure_memory(args, n, k) for k in ks}  # after the builds above: cached networks
    rows = []
    for k in ks:
        (raw, vehicles), (trl, trl_agents, trl_scenes, sumo_us, env_us, restarted) = (
            best[("raw", k)],
            best[("torchrl", k)],
        )
        reset_s, join_steps = best[("reset", k)]
        rows.append(
            {
                "agents": n,
                "num_envs": k,
                "slots": k * n,
                "vehicles": round(vehicles, 1),
                "torchrl_steps_per_s": trl,
                "torchrl_agent_steps_per_s": trl_agents,
                "torchrl_scene_steps_per_s": trl_scenes,
                "sumo_us_per_scene": sumo_us,
                "env_us_per_scene": env_us,
                "scenes_restarted": restarted,
                "raw_steps_per_s": raw,
                "raw_us_per_scene": 1e6 / (raw * k),
                "torchrl_cost_vs_raw": raw / trl,
                "scene_reset_ms": reset_s * 1e3,
                "scene_reset_join_steps": join_steps,
                "rss_mb": memory[k]["rss_mb"],
                "memory_mb_per_scene": None,
                "speedup_vs_k1": None,
                "speedup_ceiling": None,
            }
        )
    base = rows[0]  # K=1
    for r in rows:
        r["speedup_vs_k1"] = r["torchrl_agent_steps_per_s"] / base["torchrl_agent_steps_per_s"]
        # what the speedup would be if everything but SUMO's own step cost nothing at this K:
        # K=1's whole step time over K scenes' SUMO time, K times (steps, not agent-steps)
        r["speedup_ceiling"] = 1e6 / base["torchrl_steps_per_s"] / r["sumo_us_per_scene"]
        if r["num_envs"] > 1:
            r["memory_mb_per_scene"] = (r["rss_mb"] - base["rss_mb"]) / (r["num_envs"] - 1)
    return rows


def print_scenes(rows: list[dict]) -> None:
    print(
        f"{'egos':>4} {'K':>3} {'vehicles':>8} {'trl/s':>6} {'trl agent-st/s':>14} {'scene-st/s':>10} "
        f"{'speedup':>7} {'ceiling':>7} {'sumo us/sc':>10} {'env us/sc':>9} {'raw/s':>6} {'raw us/sc':>9} "
        f"{'trl/raw':>7} "
        f"{'reset ms':>8} {'rss MB':>7} {'MB/scene':>8} {'restarts':>8}"
    )
    for r in rows:
        mb = "-" if r["memory_mb_per_scene"] is None else f"{r['memory_mb_per_scene']:.1f}"
        print(
            f"{r['agents']:>4} {r['num_envs']:>3} {r['vehicles']:>8.1f} {r['torchrl_steps_per_s']:>6.0f} "
            f"{r['torchrl_agent_steps_per_s']:>14.0f} {r['torchrl_scene_steps_per_s']:>10.0f} "
            f"{r['speedup_vs_k1']:>7.2f} {r['speedup_ceiling']:>7.2f} {r['sumo_us_per_scene']:>10.0f} "
            f"{r['env_us_per_scene']:>9.0f} "
            f"{r['raw_steps_per_s']:>6.0f} {r['raw_us_per_scene']:>9.0f} {r['torchrl_cost_vs_raw']:>7.2f} "
            f"{r['scene_reset_ms']:>8.2f} {r['rss_mb']:>7.0f} {mb:>8} {r['scenes_restarted']:>8}"
        )


def check_targets(egos_rows: list[dict], scene_rows: list[dict]) -> list[dict]:
    """Each target: what it asks, the measured value, passed (None: not measured in this run)."""
    checks = []

    def check(name, wanted, value, ok, note=None):
        checks.append({"target": name, "wanted": wanted, "value": value, "passed": ok, "note": note})

    pz = [r for r in egos_rows if r["agents"] == TARGET_PZ_AGENTS]
    check(
        f"PettingZoo view at {TARGET_PZ_AGENTS} egos vs raw (raw/pz)",
        f"<= {TARGET_PZ_COST}",
        pz[0]["pettingzoo_cost_vs_raw"] if pz else None,
        bool(pz[0]["pettingzoo_cost_vs_raw"] <= TARGET_PZ_COST) if pz else None,
    )
    for n in sorted({r["agents"] for r in scene_rows}):
        group = [r for r in scene_rows if r["agents"] == n]
        at = [r for r in group if r["num_envs"] == TARGET_SPEEDUP_K]
        check(
            f"TorchRL agent-steps/s at K={TARGET_SPEEDUP_K} vs K=1, {n} egos",
            f">= {TARGET_SPEEDUP}x",
            at[0]["speedup_vs_k1"] if at else None,
            bool(at[0]["speedup_vs_k1"] >= TARGET_SPEEDUP) if at else None,
            f"SUMO's own step alone allows at most {at[0]['speedup_ceiling']:.2f}x" if at else None,
        )
        worst = max(group, key=lambda r: r["scene_reset_ms"])
        check(
            f"one scene reset (ms, worst K={worst['num_envs']}), {n} egos",
            f"< {TARGET_RESET_MS}",
            worst["scene_reset_ms"],
            bool(worst["scene_reset_ms"] < TARGET_RESET_MS),
        )
        mem = [r for r in group if r["memory_mb_per_scene"] is not None]
        top = max(mem, key=lambda r: r["memory_mb_per_scene"]) if mem else None
        check(
            "memory per extra scene (MB, worst" + (f" K={top['num_envs']}" if top else "") + f"), {n} egos",
            f"< {TARGET_MB_PER_SCENE}",
            top["memory_mb_per_scene"] if top else None,
            bool(top["memory_mb_per_scene"] < TARGET_MB_PER_SCENE) if top else None,
        )
    return checks


def print_targets(checks: list[dict]) -> None:
    for c in checks:
        verdict = {True: "PASS", False: "FAIL", None: "n/a (not measured in this run)"}[c["passed"]]
        value = "-" if c["value"] is None else f"{c['value']:.2f}"
        note = f"; {c['note']}" if c.get("note") else ""
        print(f"{verdict:<4}  {c['target']}: {value} (target {c['wanted']}{note})")


def run_egos(args, rng) -> list[dict]:
    """The egos section: one row per ego count N (one scene, the PettingZoo view)."""
    rows = []
    for n in args.agents:
        best: dict = {}

        def keep(mode, value, best=best):  # the best round of each mode (steps/s first)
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
            env = marl_drive.make_env(
                args.scenario, n_agents=n, seed=0, safety=args.safety, observations=VECTOR_KINDS + IMAGE_KINDS
            )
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
    return rows


def print_egos(rows: list[dict]) -> None:
    print(
        f"{'egos':>4} {'vehicles':>8} {'raw/s':>7} {'core/s':>7} {'core agent-st/s':>15} {'pz/s':>7} "
        f"{'pz agent-st/s':>13} {'core/raw':>8} {'pz/raw':>6} {'cont/s':>7} {'cont cost':>9} "
        f"{'img/s':>6} {'img ms/agent':>12} {'overhead us':>11} {'reset ms':>8}"
    )
    for r in rows:
        print(
            f"{r['agents']:>4} {r['vehicles']:>8.1f} {r['raw_steps_per_s']:>7.0f} {r['core_steps_per_s']:>7.0f} "
            f"{r['core_agent_steps_per_s']:>15.0f} {r['pettingzoo_steps_per_s']:>7.0f} "
            f"{r['pettingzoo_agent_steps_per_s']:>13.0f} {r['core_cost_vs_raw']:>8.2f} "
            f"{r['pettingzoo_cost_vs_raw']:>6.2f} {r['continuous_steps_per_s']:>7.0f} "
            f"{r['continuous_cost_vs_lane']:>9.2f} {r['images_steps_per_s']:>6.0f} "
            f"{r['image_ms_per_agent_step']:>12.3f} {r['core_overhead_us']:>11.0f} {r['reset_ms']:>8.1f}"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="loop")
    p.add_argument(
        "--agents",
        type=int,
        nargs="+",
        default=None,
        help="ego counts (per scene with --num-envs); default 1 4 16, with --num-envs 4",
    )
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--safety", default="on", help="ego safety level (on keeps episodes running)")
    p.add_argument(
        "--num-envs",
        type=int,
        nargs="+",
        default=None,
        metavar="K",
        help="also run the scenes section: K scenes in one simulation (K=1 is always added)",
    )
    p.add_argument("--scenes-only", action="store_true", help="with --num-envs: skip the egos section")
    p.add_argument("--memory-probe", type=int, default=None, metavar="K", help=argparse.SUPPRESS)
    p.add_argument(
        "--out",
        default=None,
        help="JSON file (default results/env_throughput.json, with --num-envs results/env_scenes.json)",
    )
    args = p.parse_args(argv)
    scenes = args.num_envs is not None
    if args.agents is None:
        args.agents = [4] if scenes or args.memory_probe is not None else [1, 4, 16]
    if args.memory_probe is not None:
        memory_probe(args, args.agents[0], args.memory_probe)
        return 0
    if scenes and min(args.num_envs) < 1:
        p.error("--num-envs: every K must be >= 1")
    if args.scenes_only and not scenes:
        p.error("--scenes-only needs --num-envs")
    if args.out is None:
        args.out = os.path.join(
            os.path.dirname(os.path.abspath(__file__)),
            "results",
            "env_scenes.json" if scenes else "env_throughput.json",
        )
    rng = np.random.default_rng(0)
    rows = [] if args.scenes_only else run_egos(args, rng)
    scene_rows = [row for n in args.agents for row in run_scenes(args, n)] if scenes else []
    if rows:
        print_egos(rows)
    out = {
        "scenario": args.scenario,
        "steps": args.steps,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "results": rows,
    }
    if scenes:
        if rows:
            print()
        print_scenes(scene_rows)
        print()
        checks = check_targets(rows, scene_rows)
        print_targets(checks)
        out.update(rounds=ROUNDS, scenes=scene_rows, targets=checks)
    elif any(r["agents"] == TARGET_PZ_AGENTS for r in rows):
        print_targets(check_targets(rows, [])[:1])
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
