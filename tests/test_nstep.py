"""n-step returns per ego, on batches stepped in real SUMO the way collectors step them
(partial resets, respawned egos), checked against a plain loop over every ego and step."""

from __future__ import annotations

import pytest
import torch

import marl_drive
from marl_drive.losses import dqn_loss, n_step_returns, use_n_step
from marl_drive.losses.nstep import STEPS_KEY
from marl_drive.models import ModelConfig, greedy_q_policy, q_network
from marl_drive.models.policies import action_spec

GROUP = "agents"
GAMMA = 0.9


@pytest.fixture(scope="module")
def batch():
    """Two scenes of the loop, 4 egos each, respawn, short episodes and many collisions
    (safety off): [scenes, time] like a collector's batch, with egos ending mid-batch."""
    env = marl_drive.make_torchrl_env(
        "loop", n_agents=4, num_envs=2, seed=0, respawn=True, safety="off", episode_steps=60, density=10.0
    )
    try:
        gen = torch.Generator().manual_seed(0)
        td = env.reset()
        steps = []
        for _ in range(90):
            td.set((GROUP, "action"), torch.randint(0, 4, (2, 4), generator=gen))
            td, nxt = env.step_and_maybe_reset(td)
            steps.append(td.clone())
            td = nxt
        spec_env = env
    finally:
        env.close()
    return spec_env, torch.stack(steps, dim=1)


def reference(data, n: int):
    """The n-step reward, window length and last step of the window, by a loop."""
    reward = data["next", GROUP, "reward"].squeeze(-1)
    done = data["next", GROUP, "done"].squeeze(-1)
    K, T, N = reward.shape
    summed = torch.zeros(K, T, N)
    length = torch.zeros(K, T, N, dtype=torch.long)
    for k in range(K):
        for i in range(N):
            for t in range(T):
                for j in range(n):
                    if t + j >= T:
                        break
                    summed[k, t, i] += GAMMA**j * reward[k, t + j, i]
                    length[k, t, i] = j + 1
                    if done[k, t + j, i]:
                        break
    return summed, length


@pytest.mark.parametrize("n", [2, 5])
def test_n_step_windows_stop_at_each_egos_done_and_at_the_batch_end(batch, n):
    _, data = batch
    done = data["next", GROUP, "done"].squeeze(-1)
    assert done.sum() >= 4, "the rollout should end several egos mid-batch"
    before = data["next", GROUP, "reward"].clone()
    out = n_step_returns(data, n, GAMMA)
    summed, length = reference(data, n)
    torch.testing.assert_close(out["next", GROUP, "reward"].squeeze(-1), summed)
    assert torch.equal(out[STEPS_KEY].squeeze(-1).long(), length)
    assert (length < n).any() and (length == n).any()
    # the next observation and flags are those of the window's last step
    K, T, N = length.shape
    last = torch.arange(T).view(1, T, 1) + length - 1
    for key in [("observation", "ego"), "done", "terminated", "mask"]:
        want = data["next", GROUP, *((key,) if isinstance(key, str) else key)]
        idx = last.view(K, T, N, *([1] * (want.ndim - 3))).expand_as(want)
        got = out["next", GROUP, *((key,) if isinstance(key, str) else key)]
        assert torch.equal(got, want.gather(1, idx)), key
    # a window never runs past a done: where it stopped short of n inside the batch, it ended on one
    short = (length < n) & (last < T - 1)
    assert out["next", GROUP, "done"].squeeze(-1)[short].all()
    # the collected batch itself is left as it was
    assert torch.equal(data["next", GROUP, "reward"], before)
    assert STEPS_KEY not in data.keys(True)


def test_n_step_one_is_the_batch_and_zero_is_refused(batch):
    _, data = batch
    assert n_step_returns(data, 1, GAMMA) is data
    with pytest.raises(ValueError, match="n >= 1"):
        n_step_returns(data, 0, GAMMA)


def test_dqn_targets_discount_by_the_window_length(batch):
    env, data = batch
    qnet = q_network(env, ModelConfig(hidden=16))
    loss = dqn_loss(greedy_q_policy(env, qnet), action_spec(env), gamma=GAMMA)
    use_n_step(loss, 3)
    out = n_step_returns(data, 3, GAMMA).reshape(-1)
    reward = out["next", GROUP, "reward"]
    next_value = torch.randn(reward.shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        target = loss.value_estimator.value_estimate(out.clone(False), next_value=next_value)
    steps = out[STEPS_KEY]
    live = ~out["next", GROUP, "terminated"]
    assert (steps > 1).any() and (~live).any()
    torch.testing.assert_close(target, reward + GAMMA**steps * live * next_value)


@pytest.mark.parametrize(
    "algo, extra",
    [("dqn", []), ("sac", ["env.action=lane"]), ("sac", ["env.action=continuous"])],
)
def test_training_with_n_step_returns_and_refusals(tmp_path, algo, extra):
    from marl_drive.train import compose, train_from_config
    from marl_drive.train.config import ConfigError
    from test_train_algorithms import assert_parameters_moved, fast_config

    with pytest.raises(ConfigError, match="algo.n_steps=0: must be at least 1"):
        compose([f"algo={algo}", "algo.n_steps=0"])
    if algo == "sac":
        with pytest.raises(ConfigError, match="centralised_critic=true: each ego's window ends at its own step"):
            compose(["algo=sac", "algo.n_steps=3", "algo.centralised_critic=true"])
    cfg = fast_config(tmp_path, algo, "env.n_agents=3", "env.num_envs=2", "algo.n_steps=3", *extra)
    result = train_from_config(cfg)
    assert result["counters"].iterations == 2 and result["counters"].updates > 0
    state = torch.load(tmp_path / "run" / "checkpoints" / "iter_000002.pt", weights_only=False)
    stored = state["buffer"]["_storage"]["_storage"]["agents.steps_to_next_obs"][:32]  # 32 frames collected
    assert stored.max() == 3 and stored.min() >= 1  # the replayed transitions carry their window
    assert_parameters_moved(tmp_path / "run")
