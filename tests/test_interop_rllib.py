"""marl_drive.interop.rllib_env: an RLlib MultiAgentEnv on the core's arrays (RLlib's current API
stack). Its episodes follow RLlib's multi-agent conventions, and RLlib PPO trains on it with a
shared policy and with one policy per ego (a policy mapping), on a local Ray instance."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ray.rllib")
pytest.importorskip("pandas")  # ray[rllib]'s own dependencies (pip install -e ".[rllib]")

from marl_drive.envs import LANE_ACTIONS  # noqa: E402
from marl_drive.interop import rllib_env  # noqa: E402

pytestmark = pytest.mark.ray

ENV = {"scenario": "loop", "n_agents": 2, "seed": 0, "episode_steps": 100}
ITERATIONS = 8  # of 400 agent-steps: per-ego policies see half the data each


def random_return(episodes: int = 4) -> float:
    """Mean return of an episode (summed over the egos) with uniform random actions."""
    env = rllib_env(ENV)
    rng = np.random.default_rng(0)
    total = 0.0
    try:
        for e in range(episodes):
            obs, _ = env.reset(seed=100 + e)
            while True:
                obs, rewards, terms, truncs, _ = env.step({a: int(rng.integers(4)) for a in env.agents})
                total += sum(rewards.values())
                if terms["__all__"] or truncs["__all__"]:
                    break
    finally:
        env.close()
    return total / episodes


def test_episodes_follow_rllib_multi_agent_conventions():
    config = {**ENV, "episode_steps": 40, "done_on": {"not_moving": True}, "not_moving_seconds": 3.0}
    env = rllib_env(config)
    try:
        assert env.possible_agents == ["ego_0", "ego_1"]
        space = env.observation_spaces["ego_0"]
        obs, infos = env.reset(seed=3)
        assert set(obs) == set(infos) == {"ego_0", "ego_1"} and all(space.contains(o) for o in obs.values())
        finished = {}
        terms = truncs = {}
        for t in range(45):
            # RLlib acts for the egos with an observation that are not done: env.agents
            assert set(env.agents) == {a for a in obs if not (t and (terms[a] or truncs[a]))}
            actions = {a: LANE_ACTIONS.index("slow_down") if a == "ego_0" else 0 for a in env.agents}
            obs, rewards, terms, truncs, _ = env.step(actions)
            assert set(rewards) == set(obs) == set(terms) - {"__all__"} == set(truncs) - {"__all__"}
            assert not set(obs) & set(finished)  # an ego that finished never comes back
            for a in obs:
                if terms[a] or truncs[a]:
                    finished[a] = (t, "terminated" if terms[a] else "truncated")
            if terms["__all__"] or truncs["__all__"]:
                break
        assert finished["ego_0"][1] == "terminated" and finished["ego_1"] == (39, "truncated")
        assert finished["ego_0"][0] < 39 and truncs["__all__"] and not terms["__all__"] and env.agents == []
    finally:
        env.close()
    with pytest.raises(ValueError, match="respawn=True: an RLlib episode is one scene"):
        rllib_env({**ENV, "respawn": True})


@pytest.fixture(scope="module")
def local_ray():
    import ray
    import torch

    torch.set_num_threads(1)
    started = not ray.is_initialized()
    if started:  # a fresh local instance, never a cluster some other process started
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    from marl_drive.interop.rllib import register

    register()  # Tune keeps env names in the cluster: an instance started after an earlier one needs them again
    yield ray
    if started:
        ray.shutdown()


def train_ppo(policies: set[str], mapping, iterations: int) -> list[dict]:
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    config = (
        PPOConfig()
        .environment("marl_drive", env_config=ENV)  # the name marl_drive.interop registers
        .env_runners(num_env_runners=0)  # sample in this process (libsumo: one SUMO per process)
        .multi_agent(policies=policies, policy_mapping_fn=mapping)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={p: RLModuleSpec(model_config={"fcnet_hiddens": [64, 64]}) for p in policies}
            )
        )
        .training(train_batch_size_per_learner=400, minibatch_size=200, num_epochs=2, lr=1e-3)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        return [algo.train() for _ in range(iterations)]
    finally:
        algo.stop()


@pytest.mark.slow
@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per_ego"])
def test_rllib_ppo_trains_on_it(local_ray, shared):
    random = random_return()
    policies = {"shared"} if shared else {"ego_0", "ego_1"}
    mapping = (lambda agent_id, episode, **kw: "shared") if shared else (lambda agent_id, episode, **kw: agent_id)
    results = train_ppo(policies, mapping, iterations=ITERATIONS)
    assert set(results[-1]["learners"]) == policies | {"__all_modules__"}  # every policy was trained
    ret = results[-1]["env_runners"]["episode_return_mean"]
    print(
        f"RLlib PPO ({'shared' if shared else 'per ego'}), {ITERATIONS} iterations: episode return {ret:.1f} "
        f"vs random {random:.1f}"
    )
    assert ret > random + max(30.0, 0.25 * abs(random)), (ret, random)
