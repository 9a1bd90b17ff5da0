"""Models: keys and shapes from the env's specs, CNNs for image kinds, shared vs per-ego
parameters, decentralised vs centralised critics. The envs here never reset, so no SUMO runs."""
from __future__ import annotations

import pytest
import torch

import marl_drive
from marl_drive.envs import OBSERVATION_KINDS
from marl_drive.models import (ModelConfig, ObservationEncoder, greedy_q_policy, observation_inputs, q_network,
                               state_value_critic, stochastic_actor)
from marl_drive.models.encoders import ImageEncoder

N = 3


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def spec_env(action="lane", observations=None, n=N):
    kwargs = {} if observations is None else {"observations": observations}
    return marl_drive.make_torchrl_env("merge", n_agents=n, action=action, seed=0, **kwargs)


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def sample(env, batch=(5,)):
    td = env.full_observation_spec.rand(batch)
    return td.update(env.full_action_spec.rand(batch))


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_declared_keys_and_shapes(action):
    env = spec_env(action)
    cfg = ModelConfig(hidden=32)
    actor, critic, qnet = stochastic_actor(env, cfg), state_value_critic(env, cfg), q_network(env, cfg)
    keys, _ = observation_inputs(env)
    assert set(keys) <= set(env.full_observation_spec.keys(True, True))
    assert all(k[:2] == ("agents", "observation") for k in keys)
    td = sample(env)
    actor(td), critic(td), qnet(td)
    assert td["agents", "action"].shape == env.full_action_spec["agents", "action"].shape[:0] + (5,) + \
        env.full_action_spec["agents", "action"].shape
    assert env.full_action_spec["agents", "action"].is_in(td["agents", "action"][0])
    assert td["agents", "action_log_prob"].shape == (5, N)
    assert td["agents", "state_value"].shape == (5, N, 1)
    assert ("agents", "action") in actor.out_keys and ("agents", "state_value") in critic.out_keys
    if action == "lane":
        assert td["agents", "action_value"].shape == (5, N, 4)
        policy = greedy_q_policy(env, qnet)
        policy(td)
        assert torch.equal(td["agents", "action"], td["agents", "action_value"].argmax(-1))
    else:
        assert ("agents", "action") in qnet.in_keys
        assert td["agents", "state_action_value"].shape == (5, N, 1)


def test_image_kinds_get_a_cnn_and_vector_kinds_an_mlp():
    env = spec_env(observations=OBSERVATION_KINDS)
    _, leaves = observation_inputs(env)
    images = [leaf for leaf in leaves if leaf.is_image]
    assert len(images) == 3  # occupancy_grid, drivable_area, top_down_rgb
    enc = ObservationEncoder(leaves, hidden=16)
    assert sum(isinstance(m, ImageEncoder) for m in enc.modules()) == 3
    actor = stochastic_actor(env, ModelConfig(hidden=16))
    td = sample(env, (2,))
    actor(td)
    assert td["agents", "logits"].shape == (2, N, 4)
    # images are read as uint8 and scaled by their bound: a white image differs from a black one
    a, b = td.clone(), td.clone()
    a["agents", "observation", "top_down_rgb"].zero_()
    b["agents", "observation", "top_down_rgb"].fill_(255)
    assert not torch.allclose(actor.module[0](a)["agents", "logits"], actor.module[0](b)["agents", "logits"])


def test_shared_and_independent_parameters():
    env = spec_env()
    shared = state_value_critic(env, ModelConfig(share_params=True, hidden=32))
    independent = state_value_critic(env, ModelConfig(share_params=False, hidden=32))
    assert n_params(independent) == N * n_params(shared)
    td = sample(env, (4,))
    same = td.clone()
    same["agents", "observation"] = td["agents", "observation"][:, :1].expand(4, N).clone()  # all egos see the same
    v_shared = shared(same.clone())["agents", "state_value"]
    v_indep = independent(same.clone())["agents", "state_value"]
    assert torch.allclose(v_shared[:, 0], v_shared[:, 1])
    assert not torch.allclose(v_indep[:, 0], v_indep[:, 1])


@pytest.mark.parametrize("share", [True, False])
def test_centralised_critic_sees_every_ego(share):
    env = spec_env()
    td = sample(env, (4,))
    other = td.clone()
    other["agents", "observation", "ego"][:, 1] += 5.0  # only ego_1's observation changes
    for centralised in (False, True):
        critic = state_value_critic(env, ModelConfig(share_params=share, centralised_critic=centralised, hidden=32))
        v0 = critic(td.clone())["agents", "state_value"][:, 0]
        v1 = critic(other.clone())["agents", "state_value"][:, 0]
        assert torch.allclose(v0, v1) != centralised  # ego_0's value moves only when centralised
