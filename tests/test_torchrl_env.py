"""The TorchRL view: specs pass TorchRL's checker, agrees with the PettingZoo view, masks
finished egos, and runs inside ParallelEnv and a two-process Collector. Real SUMO."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

import marl_drive
from marl_drive.envs import ACTION_TYPES, OBSERVATION_KINDS
from marl_drive.envs.torchrl_env import GROUP

BUILTINS = marl_drive.scenarios.names()


@pytest.mark.parametrize("scenario", BUILTINS)
def test_specs_pass_check_env_specs_for_every_scenario(torchrl_env, scenario):
    env = torchrl_env(scenario, n_agents=2, seed=0)
    check_env_specs(env, seed=0)
    assert env.batch_size == torch.Size([])
    assert env.full_observation_spec[GROUP].shape == (2,)
    assert env.full_reward_spec[GROUP, "reward"].shape == (2, 1)
    assert env.full_done_spec["done"].shape == (1,)


@pytest.mark.parametrize("action", ACTION_TYPES)
def test_specs_follow_the_action_space(torchrl_env, action):
    env = torchrl_env("loop", n_agents=3, action=action, seed=0)
    check_env_specs(env, seed=0)
    space, spec = env.core.action_space, env.full_action_spec[GROUP, "action"]
    assert spec.shape == (3, *space.shape)
    if hasattr(space, "n"):
        assert spec.space.n == space.n
    else:
        assert spec.dtype == torch.float32
        assert torch.equal(spec.space.low[0], torch.as_tensor(space.low))


@pytest.mark.parametrize("kind", OBSERVATION_KINDS)
def test_specs_follow_the_observation_space(torchrl_env, kind):
    env = torchrl_env("merge", n_agents=2, observations=(kind,), seed=0)
    check_env_specs(env, seed=0)
    space = env.core.observation_space[kind]
    spec = env.full_observation_spec[GROUP, "observation", kind]
    leaves = dict(space.spaces) if hasattr(space, "spaces") else {None: space}
    for name, sub in leaves.items():
        leaf = spec if name is None else spec[name]
        assert leaf.shape == (2, *sub.shape), (kind, name)
        assert str(leaf.dtype).endswith(str(sub.dtype)), (kind, name, leaf.dtype, sub.dtype)


def test_same_episode_as_the_pettingzoo_view(torchrl_env):
    """Same seed, same actions: identical rewards, dones and observations per slot."""
    n, seed = 3, 4
    actions = np.random.default_rng(0).integers(0, 4, (700, n))
    pz = marl_drive.make_env("merge", n_agents=n, seed=seed)
    try:
        obs, _ = pz.reset(seed=seed)
        pz_rewards, pz_dones, pz_ego = [], [], [np.stack([obs[a]["ego"] for a in pz.possible_agents])]
        done = np.zeros(n, bool)
        for t in range(len(actions)):
            if not pz.agents:
                break
            obs, rew, term, trunc, _ = pz.step(
                {a: int(actions[t, i]) for i, a in enumerate(pz.possible_agents) if a in pz.agents}
            )
            pz_rewards.append([rew.get(a, 0.0) for a in pz.possible_agents])
            done |= [term.get(a, False) or trunc.get(a, False) for a in pz.possible_agents]
            pz_dones.append(done.copy())
            zero = np.zeros(pz.observation_space("ego_0")["ego"].shape, np.float32)
            pz_ego.append(np.stack([obs[a]["ego"] if a in obs else zero for a in pz.possible_agents]))
    finally:
        pz.close()
    steps = len(pz_rewards)
    assert 10 < steps < len(actions), "the episode should end within the action sequence"

    env = torchrl_env("merge", n_agents=n, seed=seed)
    env.set_seed(seed)
    td = env.reset()
    assert torch.allclose(td[GROUP, "observation", "ego"], torch.from_numpy(pz_ego[0]))
    rewards, dones, egos = [], [], []
    for t in range(steps):
        td[GROUP, "action"] = torch.as_tensor(actions[t])
        td = env.step(td)
        nxt = td["next"]
        rewards.append(nxt[GROUP, "reward"].squeeze(-1).numpy())
        dones.append(nxt[GROUP, "done"].squeeze(-1).numpy())
        egos.append(nxt[GROUP, "observation", "ego"].numpy())
        td = td["next"]
    np.testing.assert_allclose(np.array(rewards), np.array(pz_rewards, np.float32), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.array(dones), np.array(pz_dones))
    np.testing.assert_allclose(np.array(egos), np.array(pz_ego[1:]), rtol=1e-6)
    assert bool(td["done"]) and bool(td[GROUP, "done"].all())


def test_finished_egos_are_masked_with_sticky_dones(torchrl_env):
    env = torchrl_env("merge", n_agents=3, seed=1)
    td = env.reset()
    assert td[GROUP, "mask"].all() and not td[GROUP, "done"].any() and not td["done"].any()
    rollout = env.rollout(700, break_when_any_done=True)
    nxt = rollout["next"]
    done = nxt[GROUP, "done"].squeeze(-1)  # (T, n)
    mask = nxt[GROUP, "mask"]
    assert torch.equal(mask, ~done)
    assert (done[1:] >= done[:-1]).all(), "per-agent dones stay True until reset"
    assert torch.equal(nxt["done"].squeeze(-1), done.all(-1))
    assert torch.equal(nxt[GROUP, "terminated"] | nxt[GROUP, "truncated"], nxt[GROUP, "done"])
    assert bool(nxt["done"][-1]) and not nxt["done"][:-1].any()
    # after the step an ego finishes: zero reward and zero observations
    was_done = torch.cat([torch.zeros_like(done[:1]), done[:-1]])  # done before the step
    assert (nxt[GROUP, "reward"].squeeze(-1)[was_done] == 0).all()
    assert (nxt[GROUP, "observation", "ego"][was_done] == 0).all()
    assert (nxt[GROUP, "observation", "neighbors", "mask"][was_done] == 0).all()
    # the root mask of a step says which egos were live during it: the losses' mask
    assert torch.equal(rollout[GROUP, "mask"], ~was_done)
    # "observed": the slots that hold an observation, a finished ego's final one included
    # (what a centralised critic reads, also when it bootstraps a truncated ego)
    observed = nxt[GROUP, "observed"]
    assert torch.equal(observed, ~was_done) and (observed & done).any()
    assert (nxt[GROUP, "observation", "ego"][observed & done].abs().sum(-1) > 0).all()


def test_runs_in_parallel_env_and_two_process_collector():
    factories = [functools.partial(marl_drive.make_torchrl_env, "merge", n_agents=2, seed=s) for s in (0, 1)]
    penv = ParallelEnv(2, factories)
    try:
        td = penv.rollout(30, break_when_any_done=False)
        assert td.batch_size == (2, 30)
        assert td["next", GROUP, "reward"].shape == (2, 30, 2, 1)
        assert not torch.equal(td["next", GROUP, "observation", "ego"][0], td["next", GROUP, "observation", "ego"][1])
    finally:
        penv.close()
    collector = Collector(factories, None, frames_per_batch=60, total_frames=120, num_collectors=2)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    assert all(b.numel() == 60 and b["next", GROUP, "reward"].shape[-2:] == (2, 1) for b in batches)
