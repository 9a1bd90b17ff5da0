"""Evaluation rollouts: a checkpoint's deterministic policy or a baseline, driven through
the TorchRL view, per episode and ego outcomes; an optional GIF of the first episode, drawn
from its recording with a camera that follows the egos (`marl_drive.replay.video`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from ..envs.core import EVENTS
from ..envs.torchrl_env import GROUP

MASK = (GROUP, "mask")


def model_config(cfg, centralised_critic: bool = False):
    from ..train.common import model_config as make

    return make(cfg, centralised_critic)


def eval_policy(state: dict, env):
    """The deterministic policy of a checkpoint, rebuilt from its config and weights."""
    from ..models import env_policy, greedy_q_policy, q_network, stochastic_actor

    cfg = OmegaConf.create(state["config"])
    algo = state["algo"]
    model = model_config(cfg, centralised_critic=bool(cfg.algo.get("centralised_critic", False)))
    if algo == "dqn":
        qnet = q_network(env, model)
        qnet.load_state_dict(state["networks"]["qnet"])
        return greedy_q_policy(env, qnet)
    actor = stochastic_actor(env, model)
    actor.load_state_dict(state["networks"]["actor"])
    return env_policy(actor)


def baseline_policy(name: str, env, seed: int | None = None):
    """A TensorDict policy for the TorchRL `env` from a baseline name (random, keep_lane,
    sumo) or any zoo agent: one batched `act` over every slot per step. A `sumo_driven`
    agent hands the egos to SUMO's own models (its actions are ignored)."""
    from .. import zoo
    from ..policies import ZOO_NAMES

    try:
        agent = zoo.make(ZOO_NAMES.get(name, name), env=env)
    except ValueError as exc:
        raise ValueError(f"policy {name!r}: {exc}") from None
    agent.reset(seed)
    env.core.set_sumo_driven(np.full(env.core.n, bool(agent.sumo_driven)))
    dtype = env.action_spec[(GROUP, "action")].dtype

    def policy(td: TensorDictBase) -> TensorDictBase:
        obs = td.get((GROUP, "observation")).to_dict()
        obs = {
            k: ({kk: vv.numpy() for kk, vv in v.items()} if isinstance(v, dict) else v.numpy()) for k, v in obs.items()
        }
        td.set((GROUP, "action"), torch.as_tensor(np.asarray(agent.act(obs)), dtype=dtype))
        return td

    return policy


def run_episodes(
    env,
    policy,
    episodes: int,
    *,
    seed: int,
    video_path: Path | None = None,
    video_every: int = 2,
    video_size: tuple[int, int] = (640, 360),
    deterministic: bool = True,
) -> tuple[list[dict], str | None]:
    """Drive `episodes` episodes (episode k with seed `seed + k`), the policy's deterministic
    action (its mode) at each step, or with `deterministic=False` an action drawn from its
    distribution (torch's generator seeded with the episode's seed, restored afterwards, so
    that the same call draws the same actions); per
    episode and ego: return, outcome flags, mean speed while live, final route progress and
    route completion (progress / route length to the goal, goal missions only). Optionally
    a GIF (or .mp4) of the first, every `video_every`-th step, `video_size` pixels. Success is
    reaching the goal; on an endless mission (the loop) it is reaching the time limit with no
    collision, no leaving the road, not being lost and never standing still (the not_moving
    event: less than `not_moving_distance` in `not_moving_seconds`), so that an ego that
    stops for the whole episode does not count as a success."""
    from tensordict.nn import set_interaction_type
    from torchrl.envs.utils import ExplorationType, step_mdp

    results, video_note, capture = [], None, None
    if video_path is not None:
        from ..replay.recorder import Capture

        capture = Capture(env.core, limit=1)  # the first episode, kept in memory
    ev = {
        name: EVENTS.index(name)
        for name in ("reached_goal", "collision", "off_road", "lost", "reached_max_steps", "not_moving")
    }
    goal, has_goal = env.core.goal_progress.tolist(), env.core.has_goal.tolist()
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), torch.random.fork_rng(devices=[]), set_interaction_type(mode):
        for episode in range(episodes):
            env.set_seed(seed + episode)
            if not deterministic:
                torch.manual_seed(seed + episode)
            td = env.reset()
            n = env.n_agents
            flags = torch.zeros(n, len(ev), dtype=torch.bool)
            speed_sum, live_steps, steps = torch.zeros(n), torch.zeros(n), 0
            while True:
                live = td.get(MASK).clone()
                td = env.step(policy(td))
                nxt = td.get("next")
                info = nxt.get((GROUP, "info"))
                flags |= info.get("events")[:, list(ev.values())]
                speed_sum += info.get("speed") * live
                live_steps += live
                steps += 1
                if bool(nxt.get("done").all()):
                    break
                td = step_mdp(td)
            social = env.core.social_stats() if callable(getattr(env.core, "social_stats", None)) else {}
            results.append(
                {
                    "episode": episode,
                    "steps": steps,
                    **_social_counts(social),
                    "agents": [
                        {
                            "agent": f"ego_{i}",
                            "return": float(info.get("episode_return")[i]),
                            "success": bool(flags[i, 0])
                            if has_goal[i]
                            else bool(flags[i, 4]) and not bool(flags[i, 1:4].any() or flags[i, 5]),
                            "collision": bool(flags[i, 1]),
                            "off_road": bool(flags[i, 2]),
                            "mean_speed": float(speed_sum[i] / max(float(live_steps[i]), 1.0)),
                            "route_progress": float(info.get("route_progress")[i]),
                            "route_completion": (
                                min(1.0, float(info.get("route_progress")[i]) / goal[i]) if has_goal[i] else None
                            ),
                        }
                        for i in range(n)
                    ],
                }
            )
    if capture is not None:
        video_note = write_video(capture, video_path, video_every, video_size)
    return results, video_note


def write_video(capture, path: Path, every: int, size: tuple[int, int]) -> str:
    """The first captured episode as a video at `path`; returns a note on what was written."""
    from ..replay import video

    if not capture.recordings:
        return "no video: the first episode did not finish"
    rec = capture.recordings[0]
    try:
        frames = video.render(rec, size=tuple(size), every=every)
        video.write(frames, path, fps=max(1.0, 1.0 / (rec.meta["dt"] * every)))
    except Exception as exc:  # noqa: BLE001 - a video failure must not lose the evaluation
        return f"no video: rendering failed ({exc})"
    return f"video of episode 0: {path}"


SOCIAL_COUNTS = ("captured", "released", "driven_steps", "max_driven", "collision", "off_road", "reached_goal", "lost")


def _social_counts(stats: dict) -> dict:
    """An episode's social-vehicle counts (bubbles, social agents), kept apart from the egos'."""
    return {"social": {k: int(stats[k]) for k in SOCIAL_COUNTS if k in stats}} if stats else {}
