"""The `marl-drive` command line.

  marl-drive scenarios                     list the built-in scenarios
  marl-drive run [SCENARIO] [--agents N]   drive episodes with a baseline policy, print outcomes
  marl-drive train algo=ppo [key=value ...]  train (Hydra overrides; see marl_drive.train)
  marl-drive eval checkpoint=PATH [episodes=N]  evaluate a checkpoint
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _cmd_scenarios(args) -> int:
    from . import scenarios

    names = scenarios.names()
    width = max(len(n) for n in names)
    for name in names:
        print(f"{name:<{width}}  {scenarios.info(name).description}")
    return 0


def _cmd_run(args) -> int:
    from . import make_env
    from .envs.core import EVENTS, LANE_ACTIONS

    env = make_env(args.scenario, n_agents=args.agents, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    keep = LANE_ACTIONS.index("keep_lane")
    results = []
    try:
        for episode in range(args.episodes):
            obs, infos = env.reset(seed=None if args.seed is None else args.seed + episode)
            returns = {a: 0.0 for a in env.possible_agents}
            outcome = {}
            steps, t0 = 0, time.perf_counter()
            while env.agents:
                if args.policy == "random":
                    actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
                else:
                    actions = {a: keep for a in env.agents}
                obs, rewards, terms, truncs, infos = env.step(actions)
                steps += 1
                for a, r in rewards.items():
                    returns[a] += r
                    if terms[a] or truncs[a]:
                        ev = infos[a]["events"]
                        outcome[a] = {
                            "outcome": next((e for e in EVENTS if ev[e]), "done"),
                            "return": round(returns[a], 2),
                            "route_progress_m": round(infos[a]["route_progress"], 1),
                        }
            elapsed = time.perf_counter() - t0
            print(f"episode {episode}: {steps} steps in {elapsed:.2f} s ({steps / elapsed:.0f} steps/s)")
            for a in env.possible_agents:
                o = outcome[a]
                print(f"  {a:>7}: {o['outcome']:<18} return {o['return']:>8.2f}  "
                      f"progress {o['route_progress_m']:>7.1f} m")
            results.append({"episode": episode, "steps": steps, "agents": outcome})
    finally:
        env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


_FORWARDED = {"train": "marl_drive.train.cli:train", "eval": "marl_drive.train.cli:evaluate"}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in _FORWARDED:  # key=value overrides go to the training entry points
        import importlib

        module, fn = _FORWARDED[argv[0]].split(":")
        return int(getattr(importlib.import_module(module), fn)(argv[1:]) or 0)
    parser = argparse.ArgumentParser(prog="marl-drive", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("scenarios", help="list the built-in scenarios").set_defaults(fn=_cmd_scenarios)
    sub.add_parser("train", help="train an algorithm: marl-drive train algo=ppo scenario=merge ...")
    sub.add_parser("eval", help="evaluate a checkpoint: marl-drive eval checkpoint=PATH episodes=N")
    run = sub.add_parser("run", help="drive episodes with a baseline policy and print per-agent outcomes")
    run.add_argument("scenario", nargs="?", default="loop", help="built-in name or a .net.xml/.sumocfg path")
    run.add_argument("--agents", type=int, default=4)
    run.add_argument("--episodes", type=int, default=1)
    run.add_argument("--policy", choices=("random", "keep_lane"), default="random")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--json", help="also write the outcomes to this JSON file")
    run.set_defaults(fn=_cmd_run)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"marl-drive: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
