"""marl_drive.interop.sb3_vec_env: a Stable-Baselines3 VecEnv on the core's arrays, one index
per ego slot. SB3's conventions (auto-reset, terminal_observation, TimeLimit.truncated,
seeding, get_attr / env_method), SB3's own wrappers on it, and SB3 PPO learning on it."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan, VecEnv, VecMonitor, VecNormalize  # noqa: E402

from marl_drive.envs import LANE_ACTIONS  # noqa: E402
from marl_drive.interop import sb3_vec_env  # noqa: E402

SLOW_DOWN = LANE_ACTIONS.index("slow_down")
# an ego that stops is done (not_moving) after 3 s: egos finish at chosen times
STOPPING = dict(done_on={"not_moving": True}, not_moving_seconds=3.0)


def live(infos) -> np.ndarray:
    return np.array([i["live"] for i in infos])


def test_vec_env_follows_sb3_conventions():
    env = sb3_vec_env("loop", n_agents=2, num_envs=2, seed=0, episode_steps=30, **STOPPING)
    try:
        assert isinstance(env, VecEnv) and env.num_envs == 4  # scenes x egos
        space = env.observation_space
        assert isinstance(space, gymnasium.spaces.Box) and space.dtype == np.float32
        assert env.get_attr("n_agents") == [2] * 4 and env.get_attr("render_mode", [0, 1]) == [None, None]
        assert env.env_is_wrapped(Monitor) == [False] * 4
        assert env.env_method("social_stats", indices=[3]) == [env.core.social_stats()]
        with pytest.raises(ValueError, match="shares one simulation"):
            env.set_attr("foo", 1, indices=[0])
        # SB3's own wrappers: statistics, normalisation, NaN/inf checks on every step
        venv = VecNormalize(VecCheckNan(VecMonitor(env), raise_exception=True))
        obs = venv.reset()
        assert obs.shape == (4, space.shape[0]) and all(env.reset_infos[i]["live"] for i in range(4))
        actions = np.zeros(4, np.int64)
        actions[0] = SLOW_DOWN  # index 0 stops and finishes early; the others drive to the time limit
        was_live = np.ones(4, bool)
        ends = {"terminated": 0, "truncated": 0}
        for _ in range(70):
            _, _, dones, infos = venv.step(actions)
            raw = venv.unnormalize_obs(venv.get_original_obs())
            is_live = live(infos)
            assert (raw[~is_live] == 0).all()  # an index whose ego is not on the road yet: zeros
            assert not (dones & ~was_live).any()  # only an index that acted ends an episode
            for i in np.flatnonzero(dones):
                info = infos[i]
                final = info["terminal_observation"]
                assert final.shape == space.shape and np.isfinite(final).all() and np.abs(final).sum() > 0
                ends["truncated" if info["TimeLimit.truncated"] else "terminated"] += 1
                assert info["episode"]["l"] >= 1 and "r" in info["episode"]  # VecMonitor found its own
                if info["TimeLimit.truncated"]:
                    assert info["episode"]["l"] <= 30
            was_live = is_live
        assert ends["terminated"] >= 1 and ends["truncated"] >= 3, ends
    finally:
        env.close()


def test_flat_and_dict_observations_are_gymnasium_flatten_of_the_core_dict():
    env = sb3_vec_env("loop", n_agents=2, seed=1, flatten=False)
    try:
        assert isinstance(env.observation_space, gymnasium.spaces.Dict)
        assert "neighbors/features" in env.observation_space.spaces  # one level: SB3 takes no nested Dicts
        obs = env.reset()
        for i in range(2):
            assert env.observation_space.contains({k: v[i] for k, v in obs.items()})
        core_obs = env.core.reset(5).obs
        from marl_drive.interop.arrays import Observations

        flat = Observations(env.core.observation_space, flatten=True)(core_obs)
        for i in range(2):
            row = {k: ({s: w[i] for s, w in v.items()} if isinstance(v, dict) else v[i]) for k, v in core_obs.items()}
            np.testing.assert_array_equal(flat[i], gymnasium.spaces.flatten(env.core.observation_space, row))
        env.reset()
        model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, device="cpu", seed=0)
        model.learn(64)  # SB3's Dict policies take it as it is
    finally:
        env.close()


def test_seed_replays_the_same_episodes():
    env = sb3_vec_env("loop", n_agents=2, num_envs=2, seed=0, episode_steps=20)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, (30, 4))

    def run(seed):
        assert env.seed(seed) == [seed] * 4
        out = [env.reset()]
        for a in actions:
            obs, rewards, dones, _ = env.step(a)
            out += [obs, rewards, dones]
        return out

    try:
        first, again, other = run(7), run(7), run(8)
        for a, b in zip(first, again, strict=False):
            np.testing.assert_array_equal(a, b)
        assert any(not np.array_equal(a, b) for a, b in zip(first, other, strict=False))
    finally:
        env.close()


def test_without_respawn_a_finished_index_waits_for_its_scene_and_never_repeats_its_end():
    env = sb3_vec_env("loop", n_agents=2, num_envs=2, seed=0, respawn=False, episode_steps=40, **STOPPING)
    try:
        env.reset()
        actions = np.zeros(4, np.int64)
        actions[[0, 1]] = SLOW_DOWN  # both egos of scene 0 stop: scene 0 restarts alone, scene 1 goes on
        history = []
        for _ in range(45):
            _, rewards, dones, infos = env.step(actions)
            history.append((dones.copy(), live(infos), rewards.copy()))
        done_at = {i: [t for t, (d, _, _) in enumerate(history) if d[i]] for i in range(4)}
        t0 = done_at[0][0]
        assert done_at[0] == done_at[1] == [t0] and t0 < 39  # scene 0 ended early, once
        assert done_at[2] == done_at[3] == [39]  # scene 1 at its time limit
        assert not history[t0][1][:2].any() and history[t0][1][2:].all()  # scene 0 restarted alone:
        d, is_live, rewards = history[t0 + 1]  # its new egos enter during the next step (reward 0, no end)
        assert is_live.all() and (rewards[:2] == 0).all() and not d.any()
    finally:
        env.close()


class RandomActions:
    """Uniform random actions with SB3's `predict` signature (for `evaluate_policy`)."""

    def __init__(self, space, seed=0):
        self.space, self.rng = space, np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return self.rng.integers(0, self.space.n, len(obs)), None


@pytest.mark.slow
def test_sb3_ppo_learns_on_it():
    import torch

    torch.set_num_threads(1)
    env = sb3_vec_env("loop", n_agents=2, num_envs=4, seed=0, episode_steps=200)
    try:
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=128,
            batch_size=256,
            n_epochs=4,
            learning_rate=1e-3,
            seed=0,
            device="cpu",
            policy_kwargs=dict(net_arch=[64, 64]),
        )
        model.learn(8192)
        env.seed(123)
        trained, _ = evaluate_policy(model, env, n_eval_episodes=16, deterministic=True, warn=False)
        env.seed(123)
        random, _ = evaluate_policy(RandomActions(env.action_space), env, n_eval_episodes=16, warn=False)
    finally:
        env.close()
    print(f"SB3 PPO on sb3_vec_env (8192 agent-steps): mean return {trained:.1f} vs random {random:.1f}")
    assert trained > random + max(50.0, 0.25 * abs(random)), (trained, random)
