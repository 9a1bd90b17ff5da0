"""Where a trained frame's time goes: a real `marl-drive train` run (DQN, PPO or SAC), in one
process (`collector.isolate=false`), with timers on the parts it is made of:

  sumo        SUMO's own step (`libsumo.simulationStep`, `core.sim.sumo_seconds`)
  core        the rest of `DrivingCore.step` / `reset_scenes` / `reset` (reading, kernels)
  view        the TorchRL view's `_step` / `_reset` less the core (arrays -> TensorDicts)
  env step    TorchRL's `step_and_maybe_reset` less the view (specs, `step_mdp`, `_reset` keys)
  policy      the policy's forward inside the collector (one call per env step)
  collector   the rest of the collection: TorchRL's rollout loop, stacking the batch,
              trajectory ids, the supervised layer
  value       advantages (PPO's GAE) with the critic
  loss        the loss modules' forward passes during updates
  optimise    backward, gradient clipping and the optimisers' steps
  buffer      replay-buffer extend and sample (DQN, SAC)
  other       the rest of the learner: counting, logging, checkpoints

Each part is given in microseconds per frame (one step of one scene, n_agents agent-steps)
and as a share of the run's wall time. Start-up (imports, SUMO, the first iteration) is
left out: the timers start after the first batch.

  python benchmarks/frame_breakdown.py [--algos ppo dqn sac] [--num-envs 1 8] [--agents 4]
      [--scenario merge] [--frames 8000] [--frames-per-batch 800] [--out FILE]

Each (algorithm, scenes) cell trains in a subprocess of its own (libsumo holds one simulation
per process). Writes benchmarks/results/frame_breakdown.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "frame_breakdown.json"
PARTS = ("sumo", "core", "view", "env step", "policy", "collector", "value", "loss", "optimise", "buffer", "other")
ALGO_ARGS = {
    "dqn": ["env.action=lane", "algo.buffer_size=20000"],
    "ppo": ["env.action=lane"],
    "sac": ["env.action=continuous", "algo.buffer_size=20000"],
}


class Timers:
    """Inclusive wall time of nested calls; parts are made exclusive at the end."""

    def __init__(self):
        self.total = defaultdict(float)
        self.on = False

    def wrap(self, owner, name: str, key: str):
        original = getattr(owner, name)
        timers = self

        def timed(*args, **kwargs):
            if not timers.on:
                return original(*args, **kwargs)
            t = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                timers.total[key] += time.perf_counter() - t

        timed.__wrapped__ = original
        setattr(owner, name, timed)


def instrument(timers: Timers, state: dict) -> None:
    """Timers on the classes a training run goes through (before the run builds them)."""
    from torchrl.collectors import Collector
    from torchrl.data import ReplayBuffer
    from torchrl.envs import EnvBase
    from torchrl.objectives.value import ValueEstimatorBase

    from marl_drive.collectors.supervised import SupervisedCollector
    from marl_drive.envs.core.core import DrivingCore
    from marl_drive.envs.torchrl_env import DrivingTorchEnv
    from marl_drive.losses.composition import ComposedLoss
    from marl_drive.train.updates import Optimisers

    for name in ("step", "reset_scenes", "reset"):
        timers.wrap(DrivingCore, name, "core+")
    for name in ("_step", "_reset"):
        timers.wrap(DrivingTorchEnv, name, "view+")
    timers.wrap(EnvBase, "step_and_maybe_reset", "env step+")
    timers.wrap(Collector, "rollout", "rollout+")
    timers.wrap(ComposedLoss, "forward", "loss")
    timers.wrap(Optimisers, "step", "optimise")
    for name in ("extend", "sample"):
        timers.wrap(ReplayBuffer, name, "buffer")
    for cls in ValueEstimatorBase.__subclasses__():
        if "forward" in cls.__dict__:
            timers.wrap(cls, "forward", "value")

    init = Collector.__init__

    def init_and_time_policy(self, *args, **kwargs):  # the policy as the collector calls it
        init(self, *args, **kwargs)
        policy = self._wrapped_policy

        def timed_policy(td, *a, **k):
            t = time.perf_counter()
            try:
                return policy(td, *a, **k)
            finally:
                if timers.on:
                    timers.total["policy"] += time.perf_counter() - t

        self._wrapped_policy = timed_policy

    Collector.__init__ = init_and_time_policy

    iterate = SupervisedCollector.__iter__

    def timed_iter(self):  # collection = inside next(); learning = between batches
        it = iterate(self)
        while True:
            t = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                return
            if timers.on:
                timers.total["collect+"] += time.perf_counter() - t
                state["frames"] += batch.numel()
            else:  # the first batch: start timing now
                timers.on = True
                state["start"] = time.perf_counter()
                state["sumo0"] = _SUMO[0]
            yield batch

    SupervisedCollector.__iter__ = timed_iter


_SUMO = [0.0]  # SUMO's step time in this process (every Sim's `sumo_seconds`, summed)


def cell(algo: str, num_envs: int, agents: int, scenario: str, frames: int, fpb: int, extra: list[str]) -> dict:
    """Train one cell here (call in a subprocess) and return its breakdown."""
    from marl_drive.envs.core import sim
    from marl_drive.train.cli import train_from_config
    from marl_drive.train.config import compose

    step = sim.Sim.step

    def step_and_count(self, *a, **k):
        before = self.sumo_seconds
        try:
            return step(self, *a, **k)
        finally:
            _SUMO[0] += self.sumo_seconds - before

    sim.Sim.step = step_and_count

    timers, state = Timers(), {"frames": 0, "start": None, "sumo0": 0.0}
    instrument(timers, state)
    run_dir = tempfile.mkdtemp(prefix=f"breakdown-{algo}-")
    over = [
        f"scenario={scenario}",
        f"env.n_agents={agents}",
        f"env.num_envs={num_envs}",
        f"collector.total_frames={frames}",
        f"collector.frames_per_batch={fpb}",
        "collector.isolate=false",
        "logger=csv",
        f"run_dir={run_dir}",
        *ALGO_ARGS[algo],
        *extra,
    ]
    cfg = compose(over, algo=algo)
    train_from_config(cfg)
    wall = time.perf_counter() - state["start"]
    t = timers.total
    sumo = _SUMO[0] - state["sumo0"]
    parts = {
        "sumo": sumo,
        "core": t["core+"] - sumo,
        "view": t["view+"] - t["core+"],
        "env step": t["env step+"] - t["view+"],
        "policy": t["policy"],
        "collector": t["collect+"] - t["env step+"] - t["policy"],
        "value": t["value"],
        "loss": t["loss"],
        "optimise": t["optimise"],
        "buffer": t["buffer"],
    }
    parts["other"] = wall - sum(parts.values())
    n = state["frames"]
    return {
        "algo": algo,
        "num_envs": num_envs,
        "agents": agents,
        "scenario": scenario,
        "frames": n,
        "wall_s": wall,
        "frames_per_s": n / wall,
        "agent_frames_per_s": n * agents / wall,
        "us_per_frame": {k: 1e6 * v / n for k, v in parts.items()},
        "share": {k: v / wall for k, v in parts.items()},
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", nargs="+", default=["ppo", "dqn", "sac"], choices=sorted(ALGO_ARGS))
    p.add_argument("--num-envs", nargs="+", type=int, default=[1, 8])
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--scenario", default="merge")
    p.add_argument("--frames", type=int, default=8000)
    p.add_argument("--frames-per-batch", type=int, default=800)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="more training overrides")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--cell", help=argparse.SUPPRESS)  # internal: run one cell, print its JSON
    args = p.parse_args()

    if args.cell:
        algo, k = args.cell.split(":")
        row = cell(algo, int(k), args.agents, args.scenario, args.frames, args.frames_per_batch, args.set)
        print("CELL " + json.dumps(row))
        return 0

    rows = []
    for algo in args.algos:
        for k in args.num_envs:
            cmd = [
                sys.executable,
                __file__,
                "--cell",
                f"{algo}:{k}",
                "--agents",
                str(args.agents),
                "--scenario",
                args.scenario,
                "--frames",
                str(args.frames),
                "--frames-per-batch",
                str(args.frames_per_batch),
                "--set",
                *args.set,
            ]
            out = subprocess.run(cmd, capture_output=True, text=True)
            line = [x for x in out.stdout.splitlines() if x.startswith("CELL ")]
            if out.returncode or not line:
                print(out.stdout[-2000:], out.stderr[-4000:], file=sys.stderr)
                return 1
            rows.append(json.loads(line[-1][5:]))
            r = rows[-1]
            print(f"{algo} K={k}: {r['agent_frames_per_s']:,.0f} agent-frames/s over {r['frames']} frames", flush=True)

    head = f"{'us per frame':<12}" + "".join(f"{r['algo']} K={r['num_envs']:<4}"[:12].rjust(12) for r in rows)
    print("\n" + head)
    for part in PARTS:
        cells = "".join(f"{r['us_per_frame'][part]:8.0f} {100 * r['share'][part]:2.0f}%" for r in rows)
        print(f"{part:<12}{cells}")
    print(f"{'total':<12}" + "".join(f"{1e6 / r['frames_per_s']:8.0f}    " for r in rows))
    print(f"{'agent-fr/s':<12}" + "".join(f"{r['agent_frames_per_s']:12,.0f}" for r in rows))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "machine": {
                    "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                },
                "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
