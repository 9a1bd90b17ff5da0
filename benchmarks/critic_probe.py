"""What a DQN or SAC checkpoint's critic expects, against what happens: not a timing.

    python benchmarks/critic_probe.py runs/sac-intersection-s0 [--episodes 10] [--seed 10000]

Drives `--episodes` evaluation episodes with the checkpoint's deterministic policy (the
episodes of `marl-drive eval`, one scene, as its config has them) and records, at every
step of every live ego, the critic's value of each action (DQN: Q(o, .); discrete SAC: the
smaller of its twin soft Q(o, .)) and the reward. Then it compares the value of the action
taken with the discounted return the ego really got from that step on (gamma of the
checkpoint), by outcome (goal, collision, time-out, other: off the road or lost), and in
the last steps before each
collision: a critic that has taken in the collision penalty values those states far below
the others. With a full checkpoint (one a run wrote, not a slim shipped one), it also counts
the collisions among the live transitions of the replay buffer. Lane actions only (DQN and
discrete SAC); prints a table and writes benchmarks/results/critic_probe.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict.nn import set_interaction_type
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, step_mdp

from marl_drive.envs.core import EVENTS
from marl_drive.envs.torchrl_env import GROUP
from marl_drive.losses import sac_loss
from marl_drive.models import q_network, stochastic_actor
from marl_drive.models.policies import action_spec
from marl_drive.train import common
from marl_drive.train.checkpoints import load_module_state

OUT = Path(__file__).resolve().parent / "results"
BEFORE = (1, 2, 3, 5, 10, 20, 40)  # steps before a collision at which the critic is read


def critic_and_policy(state: dict, env):
    """(q(td) -> (N, actions) values, the deterministic policy, alpha or None) of a checkpoint."""
    cfg = OmegaConf.create(state["config"])
    model = common.model_config(cfg, centralised_critic=bool(cfg.algo.get("centralised_critic", False)))
    if state["algo"] == "dqn":
        policy = common.eval_policy(state, env)
        qnet = policy[0]  # greedy_q_policy: the Q network, then the argmax
        return (lambda td: qnet(td.clone()).get((GROUP, "action_value"))), policy, None
    spec = action_spec(env)
    if state["algo"] != "sac" or "loss" not in state or not isinstance(spec, Categorical):
        raise SystemExit(
            f"{state['path']}: give a DQN checkpoint, or a full SAC one (with its loss, as a run writes it) "
            "trained with lane actions"
        )
    actor, qnet = stochastic_actor(env, model), q_network(env, model)
    a = cfg.algo
    loss = sac_loss(actor, qnet, spec, gamma=a.gamma, alpha_init=a.alpha_init, target_entropy=a.target_entropy)
    load_module_state(loss, {k[len("base.") :]: v for k, v in state["loss"].items() if k.startswith("base.")})
    actor.load_state_dict(state["networks"]["actor"])

    def q(td):  # the smallest twin, as SAC's targets and actor use it
        values = []
        for k in range(loss.num_qvalue_nets):
            with loss.qvalue_network_params[k].to_module(loss.qvalue_network):
                values.append(loss.qvalue_network(td.clone()).get((GROUP, "action_value")))
        return torch.stack(values).amin(dim=0)

    return q, actor, float(loss.log_alpha.detach().exp())


def episodes(env, q, policy, count: int, seed: int) -> list[dict]:
    """Per ego-episode: outcome, and per live step the action values, the action and the reward."""
    collision, goal = EVENTS.index("collision"), EVENTS.index("reached_goal")
    other = [EVENTS.index(e) for e in ("off_road", "lost")]
    out = []
    with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
        for episode in range(count):
            env.set_seed(seed + episode)
            td = env.reset()
            n = env.n_agents
            steps: list[list] = [[] for _ in range(n)]
            outcome = ["time-out"] * n
            while True:
                live = td.get((GROUP, "mask")).reshape(-1).clone()
                values = q(td).reshape(n, -1)
                td = env.step(policy(td))
                action = td.get((GROUP, "action")).reshape(-1)
                nxt = td.get("next")
                reward = nxt.get((GROUP, "reward")).reshape(-1)
                events = nxt.get((GROUP, "info")).get("events").reshape(n, -1)
                for i in np.flatnonzero(live.numpy()):
                    steps[i].append((values[i].numpy().copy(), int(action[i]), float(reward[i])))
                    if events[i, collision]:
                        outcome[i] = "collision"
                    elif events[i, goal]:
                        outcome[i] = "goal"
                    elif events[i, other].any():
                        outcome[i] = "other"
                if bool(nxt.get("done").all()):
                    break
                td = step_mdp(td)
            out += [{"episode": episode, "ego": i, "outcome": outcome[i], "steps": steps[i]} for i in range(n)]
    return out


def analyse(runs: list[dict], gamma: float) -> dict:
    """Per outcome, the mean value of the action taken and the mean discounted return from
    each step on; and the same k steps before the last step of each collided ego (its
    collision), with the spread of the values over the actions there."""
    for r in runs:
        rewards = [s[2] for s in r["steps"]]
        ret, g = np.zeros(len(rewards)), 0.0
        for k in range(len(rewards) - 1, -1, -1):
            g = rewards[k] + gamma * g
            ret[k] = g
        r["return"] = ret
        r["values"] = np.array([s[0] for s in r["steps"]]).reshape(len(rewards), -1)
        r["taken"] = np.array([s[0][s[1]] for s in r["steps"]])
    by_outcome = {}
    for outcome in ("goal", "collision", "time-out", "other"):
        rows = [r for r in runs if r["outcome"] == outcome and len(r["steps"])]
        if rows:
            by_outcome[outcome] = {
                "ego_episodes": len(rows),
                "mean_q_taken": float(np.concatenate([r["taken"] for r in rows]).mean()),
                "mean_return": float(np.concatenate([r["return"] for r in rows]).mean()),
            }
    before = {}
    crashes = [r for r in runs if r["outcome"] == "collision"]
    for k in BEFORE:
        rows = [r for r in crashes if len(r["steps"]) >= k]
        if rows:
            before[k] = {
                "ego_episodes": len(rows),
                "mean_q_taken": float(np.mean([r["taken"][-k] for r in rows])),
                "mean_return": float(np.mean([r["return"][-k] for r in rows])),
                "q_spread_over_actions": float(np.mean([np.ptp(r["values"][-k]) for r in rows])),
            }
    return {"by_outcome": by_outcome, "before_collision": before}


def buffer_collisions(state: dict) -> dict | None:
    """Collisions among the live transitions of a full checkpoint's replay buffer."""
    saved = state.get("buffer", {}).get("_storage", {})
    storage, length = saved.get("_storage"), saved.get("_len")
    if not isinstance(storage, dict) or not length or "next.agents.info.events" not in storage:
        return None
    live = storage["agents.mask"][:length]
    crashed = storage["next.agents.info.events"][:length, :, EVENTS.index("collision")] & live
    return {"live_transitions": int(live.sum()), "collisions": int(crashed.sum())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a checkpoint file or run folder (its latest checkpoint)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=None, help="first episode seed (default: training seed + 10000)")
    p.add_argument("--out", type=Path, default=OUT / "critic_probe.json")
    args = p.parse_args(argv)
    state = common.load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(state["config"])
    seed = args.seed if args.seed is not None else int(cfg.seed) + 10_000
    env = common.spec_env(cfg)
    try:
        q, policy, alpha = critic_and_policy(state, env)
        runs = episodes(env, q, policy, args.episodes, seed)
    finally:
        env.close()
    report = {
        "checkpoint": state["path"],
        "algo": state["algo"],
        "frames": int(state["counters"]["frames"]),
        "scenario": str(cfg.scenario.name),
        "episodes": args.episodes,
        "first_seed": seed,
        "gamma": float(cfg.algo.gamma),
        "alpha": alpha,
        **analyse(runs, float(cfg.algo.gamma)),
        "replay_buffer": buffer_collisions(state),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"{report['algo']} at {report['frames']} frames on {report['scenario']}, {args.episodes} episodes", end="")
    print(f", alpha {alpha:.3f}" if alpha is not None else "")
    print(f"{'outcome':>16} {'ego-episodes':>12} {'mean Q(o,a)':>12} {'mean return':>12}")
    for name, row in report["by_outcome"].items():
        print(f"{name:>16} {row['ego_episodes']:>12} {row['mean_q_taken']:>12.2f} {row['mean_return']:>12.2f}")
    for k, row in report["before_collision"].items():
        print(
            f"{f'{k} before crash':>16} {row['ego_episodes']:>12} {row['mean_q_taken']:>12.2f} "
            f"{row['mean_return']:>12.2f}   spread over actions {row['q_spread_over_actions']:.2f}"
        )
    if report["replay_buffer"]:
        b = report["replay_buffer"]
        print(f"replay buffer: {b['collisions']} collisions in {b['live_transitions']} live transitions")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
