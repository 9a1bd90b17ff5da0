"""The shared gradient step: SAC's actor, critic and temperature each with an optimiser of
their own, each clipped on its own; checkpoints of a single optimiser still load."""

from __future__ import annotations

import pytest
import torch

from marl_drive.losses import ComposedLoss, sac_loss
from marl_drive.models import q_network, stochastic_actor
from marl_drive.models.policies import action_spec
from marl_drive.train import common
from marl_drive.train.config import compose
from marl_drive.train.sac import SAC_PARTS
from marl_drive.train.updates import Optimisers, parts


@pytest.fixture(scope="module")
def sac():
    cfg = compose(["algo=sac", "scenario=merge", "env.n_agents=2", "env.action=continuous"])
    env = common.spec_env(cfg)
    model = common.model_config(cfg)
    actor, qnet = stochastic_actor(env, model), q_network(env, model)
    loss = ComposedLoss(sac_loss(actor, qnet, action_spec(env), gamma=0.99, alpha_init=1.0), {}, [])
    env.close()
    return loss


def test_sac_parts_split_every_parameter_once(sac):
    groups = parts(sac, SAC_PARTS)
    assert set(groups) == {"actor", "critic", "alpha"}
    ids = [id(p) for params in groups.values() for p in params]
    assert len(ids) == len(set(ids)) == len(list(sac.parameters()))
    assert len(groups["alpha"]) == 1 and groups["alpha"][0].numel() == 1


def test_each_part_is_clipped_on_its_own(sac):
    torch.manual_seed(0)
    optim = Optimisers.for_loss(sac, SAC_PARTS, lr=1e-3, max_grad_norm=1.0)
    groups = optim.groups
    critic = sum((p * 1000.0).sum() for p in groups["critic"])  # huge critic gradients
    actor = sum((p * 1e-3).sum() for p in groups["actor"])  # tiny actor gradients
    optim.step(critic + actor)
    norm = lambda ps: torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in ps]))  # noqa: E731
    assert norm(groups["critic"]) == pytest.approx(1.0, rel=1e-4)  # clipped to the bound
    expected = torch.linalg.vector_norm(torch.stack([torch.full_like(p, 1e-3).norm() for p in groups["actor"]]))
    assert norm(groups["actor"]) == pytest.approx(float(expected), rel=1e-4)  # not shrunk by the critic's


def test_a_single_optimiser_checkpoint_loads_into_the_parts(sac):
    old = torch.optim.Adam(sac.parameters(), lr=3e-4)
    for p in sac.parameters():
        p.grad = torch.randn_like(p)
    old.step()
    saved = old.state_dict()
    optim = Optimisers.for_loss(sac, SAC_PARTS, lr=1e-3, max_grad_norm=1.0)
    optim.load_state_dict(saved)
    for name, opt in optim.optims.items():
        for p in optim.groups[name]:
            assert torch.equal(opt.state[p]["exp_avg"], old.state[p]["exp_avg"])
    assert {g["lr"] for g in optim.param_groups} == {3e-4}
    again = Optimisers.for_loss(sac, SAC_PARTS, lr=1e-3, max_grad_norm=1.0)
    again.load_state_dict(optim.state_dict())  # and its own format round-trips
    with pytest.raises(ValueError, match="same algorithm"):
        Optimisers.for_loss(sac, {"actor": "actor_network_params"}, lr=1e-3, max_grad_norm=1.0).load_state_dict(
            optim.state_dict()
        )


def test_a_part_learning_rate_stays_its_own_and_names_no_other_part(sac):
    optim = Optimisers.for_loss(sac, SAC_PARTS, lr=1e-3, max_grad_norm=1.0, part_lrs={"alpha": 0.05})
    optim.set_lr(2e-4)
    lrs = {name: {g["lr"] for g in opt.param_groups} for name, opt in optim.optims.items()}
    assert lrs == {"actor": {2e-4}, "critic": {2e-4}, "alpha": {0.05}}
    with pytest.raises(ValueError, match=r"learning rates for \['temperature'\]"):
        Optimisers.for_loss(sac, SAC_PARTS, lr=1e-3, max_grad_norm=1.0, part_lrs={"temperature": 0.05})
