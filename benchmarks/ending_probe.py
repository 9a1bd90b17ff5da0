"""How the egos of a checkpoint end their episodes, and how they drive just before: not a timing.

    python benchmarks/ending_probe.py results/checkpoints/ppo-loop-continuous-s0.pt [--episodes 5] [--seed 0]

Drives `--episodes` evaluation episodes with the checkpoint's deterministic policy (with
`--draw`, actions drawn from it as in training; one
scene, the checkpoint's env settings, episode k with seed `--seed` + k, as `marl-drive
eval`) and, for every ego-episode, records how it ended (collision, off_road, lost, goal,
time limit) and the step, and over its last `--window` live steps: its speed against the
lane's speed limit (steps on a lane), the swing of its lateral offset and steering angle (the mean change
from one step to the next), the throttle and brake it chose, and the nearest vehicle
ahead in its lane before the end (gap and speed). That tells racing past the limit,
steering that swings from side to side and running into the car ahead apart. Prints a
table and writes benchmarks/results/ending_probe.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict.nn import set_interaction_type
from torchrl.envs.utils import ExplorationType, step_mdp

from marl_drive.constants import EGO_FIELDS, NEIGHBOR_FIELDS
from marl_drive.envs.core import EVENTS
from marl_drive.envs.torchrl_env import GROUP
from marl_drive.train import common

OUT = Path(__file__).resolve().parent / "results"
ENDINGS = ("collision", "off_road", "lost", "reached_goal", "reached_max_steps", "not_moving")
F = {name: i for i, name in enumerate(EGO_FIELDS)}
NB = {name: i for i, name in enumerate(NEIGHBOR_FIELDS)}
# the figures of an ego-episode that the summary averages per ending
FIGURES = ("step", "speed", "speed_limit", "max_over_limit", "lateral_swing", "steering_swing", "throttle", "brake")
FIGURES += ("gap_ahead", "speed_ahead")


def ahead_in_lane(features: np.ndarray, mask: np.ndarray, half_width: float = 1.6) -> tuple[float, float] | None:
    """(gap in metres, speed) of the nearest observed vehicle ahead within half a lane of the ego's line."""
    x, y = features[:, NB["rel_x"]], features[:, NB["rel_y"]]
    ok = (mask > 0) & (x > 0) & (np.abs(y) < half_width)
    if not ok.any():
        return None
    k = int(np.argmin(np.where(ok, x, np.inf)))
    return float(x[k]), float(features[k, NB["speed"]])


def on_lane(egos: np.ndarray) -> dict:
    """Speed limit, the most above it and the lateral swing, over the steps on a lane (None with fewer than 2)."""
    on = egos[egos[:, F["lane_index"]] >= 0]  # off a lane the limit and the offset mean nothing
    if len(on) < 2:
        return dict.fromkeys(("speed_limit", "max_over_limit", "lateral_swing"))
    return {
        "speed_limit": float(on[-1, F["speed_limit"]]),
        "max_over_limit": float(np.max(on[:, F["speed"]] - on[:, F["speed_limit"]])),
        "lateral_swing": float(np.mean(np.abs(np.diff(on[:, F["lateral_offset"]])))),
    }


def episodes(env, policy, count: int, seed: int, window: int, draw: bool = False) -> list[dict]:
    """One row per ego-episode: its ending and how it drove in its last `window` live steps;
    with `draw`, actions drawn from the policy (torch seeded per episode) instead of its mode."""
    idx = [EVENTS.index(e) for e in ENDINGS]
    rows = []
    mode = ExplorationType.RANDOM if draw else ExplorationType.DETERMINISTIC
    with torch.no_grad(), torch.random.fork_rng(devices=[]), set_interaction_type(mode):
        for episode in range(count):
            env.set_seed(seed + episode)
            torch.manual_seed(seed + episode)
            td = env.reset()
            n = env.n_agents
            trace = [deque(maxlen=window) for _ in range(n)]  # each ego's last `window` live steps
            ended: list[dict | None] = [None] * n
            step = 0
            while True:
                live = td.get((GROUP, "mask")).reshape(n).clone()
                td = policy(td)
                action = td.get((GROUP, "action")).reshape(n, -1).numpy().copy()
                obs = td.get((GROUP, "observation"))
                ego = obs.get("ego").reshape(n, -1).numpy().copy()
                feats = obs.get(("neighbors", "features"))
                feats = feats.reshape(n, *feats.shape[-2:]).numpy().copy()
                mask = obs.get(("neighbors", "mask")).reshape(n, -1).numpy().copy()
                for a in np.flatnonzero(live.numpy()).tolist():
                    trace[a].append((ego[a], action[a], feats[a], mask[a]))
                td = env.step(td)
                nxt = td.get("next")
                events = nxt.get((GROUP, "info", "events")).reshape(n, -1).numpy()
                step += 1
                for a in range(n):
                    if ended[a] is None and live[a]:
                        hit = [name for name, k in zip(ENDINGS, idx, strict=True) if events[a, k]]
                        if hit:
                            ended[a] = {"ending": hit[0], "step": step}
                if bool(nxt.get("done").all()):
                    break
                td = step_mdp(td)
            for a in range(n):
                last = trace[a]
                egos = np.array([t[0] for t in last])
                acts = np.array([t[1] for t in last])
                ahead = ahead_in_lane(last[-1][2], last[-1][3])  # before its last step
                rows.append(
                    {
                        "episode": episode,
                        "agent": f"ego_{a}",
                        **(ended[a] or {"ending": "none", "step": step}),
                        "speed": float(egos[-1, F["speed"]]),
                        **on_lane(egos),
                        "steering_swing": float(np.mean(np.abs(np.diff(egos[:, F["steering"]]))))
                        if len(last) > 1
                        else None,
                        "throttle": float(acts[:, 0].mean()) if acts.shape[-1] == 3 else None,
                        "brake": float(acts[:, 1].mean()) if acts.shape[-1] == 3 else None,
                        "gap_ahead": None if ahead is None else ahead[0],
                        "speed_ahead": None if ahead is None else ahead[1],
                    }
                )
    return rows


def summarise(rows: list[dict]) -> dict:
    """Per ending: how many, and the mean of each figure over them (None where none has it)."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[r["ending"]].append(r)
    out = {}
    for ending, rs in sorted(groups.items()):
        out[ending] = {"ego_episodes": len(rs)}
        for k in FIGURES:
            values = [r[k] for r in rs if r[k] is not None]
            out[ending][k] = float(np.mean(values)) if values else None
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a checkpoint file or a run folder")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (marl-drive eval seeds=[0])")
    p.add_argument("--window", type=int, default=20, help="live steps before the end that the figures cover")
    p.add_argument("--draw", action="store_true", help="draw actions from the policy, as training does")
    p.add_argument("--out", type=Path, default=OUT / "ending_probe.json")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.window < 2:
        p.error("--episodes must be at least 1 and --window at least 2")
    state = common.load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(state["config"])
    env = common.spec_env(cfg)
    try:
        rows = episodes(env, common.eval_policy(state, env), args.episodes, args.seed, args.window, args.draw)
    finally:
        env.close()
    report = {
        "checkpoint": str(args.checkpoint),
        "algo": state["algo"],
        "scenario": str(cfg.scenario.name),
        "action": str(cfg.env.action),
        "episodes": args.episodes,
        "seed": args.seed,
        "window": args.window,
        "draw": args.draw,
        "by_ending": summarise(rows),
        "ego_episodes": rows,
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
    }
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print(f"{'ending':>18} {'n':>3} " + " ".join(f"{c:>14}" for c in FIGURES))
    for ending, s in report["by_ending"].items():
        print(f"{ending:>18} {s['ego_episodes']:>3} " + " ".join(f"{fmt(s[c]):>14}" for c in FIGURES))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
