"""Losses: keyed to the agents group, finished egos masked out of every loss, and custom
terms composed from Python or from a config entry. Batches come from real SUMO episodes."""

from __future__ import annotations

import pytest
import torch

import marl_drive
from marl_drive.losses import (
    ComposedLoss,
    Term,
    dqn_loss,
    keep_lane_bc,
    ppo_loss,
    sac_loss,
    target_updater,
    terms_from_config,
)
from marl_drive.models import ModelConfig, greedy_q_policy, q_network, state_value_critic, stochastic_actor
from marl_drive.models.policies import action_spec
from marl_drive.train import compose
from marl_drive.train import sac as sac_script
from marl_drive.train.config import loss_terms

N = 3
CFG = ModelConfig(hidden=32)


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every test here on one torch thread (conftest's one_thread)."""


def episode(action: str):
    """One whole episode (random actions) and the closed env, whose specs stay usable."""
    torch.manual_seed(0)
    env = marl_drive.make_torchrl_env("merge", n_agents=N, action=action, seed=3)
    try:
        with torch.no_grad():
            env.set_seed(3)
            data = env.rollout(700, break_when_any_done=False, auto_reset=True)
    finally:
        env.close()
    ended = data["next", "done"].squeeze(-1).nonzero()
    data = data[: int(ended[0]) + 1] if len(ended) else data
    if data["agents", "mask"].all():  # every ego lasted to the end: mask ego_0's second half
        data["agents", "mask"][data.shape[0] // 2 :, 0] = False
    return env, data


@pytest.fixture(scope="module")
def lane_episode():
    return episode("lane")


@pytest.fixture(scope="module")
def continuous_episode():
    return episode("continuous")


def with_log_prob(actor, data):
    with torch.no_grad():
        return actor(data.clone())


def perturb_finished(data):
    """Big rewards and odd observations in the slots of egos that were already done."""
    out = data.clone()
    dead = ~out["agents", "mask"]
    assert dead.any(), "the episode should have egos finishing before others"
    out["next", "agents", "reward"][dead] = 1000.0
    out["agents", "observation", "ego"][dead] = 77.0
    out["next", "agents", "observation", "ego"][dead] = -55.0
    return out


def losses(loss, data):
    torch.manual_seed(1)
    return {k: v.detach() for k, v in loss(data.clone()).items() if k.startswith("loss")}


def assert_masked(loss, data):
    before, after = losses(loss, data), losses(loss, perturb_finished(data))
    for k in before:
        assert torch.allclose(before[k], after[k], atol=1e-5), (k, before[k], after[k])


def test_dqn_loss_masks_finished_egos(lane_episode):
    env, data = lane_episode
    qnet = q_network(env, CFG)
    loss = dqn_loss(greedy_q_policy(env, qnet), action_spec(env))
    assert loss.loss_mask_key == ("agents", "mask")
    assert_masked(loss, data)
    assert loss_term_names(loss, data) == set(loss_terms(compose(["algo=dqn"]).algo))
    with pytest.raises(ValueError, match="DQN needs discrete"):
        dqn_loss(
            greedy_q_policy(env, qnet),
            marl_drive.make_torchrl_env("loop", action="continuous").full_action_spec["agents", "action"],
        )


def test_ppo_loss_masks_finished_egos(lane_episode):
    env, data = lane_episode
    actor, critic = stochastic_actor(env, CFG), state_value_critic(env, CFG)
    loss = ppo_loss(actor, critic)
    data = with_log_prob(actor, data)
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
    assert data["agents", "advantage"].shape == (data.shape[0], N, 1)
    out = loss(data.clone())
    assert {"loss_objective", "loss_critic", "loss_entropy"} <= set(out.keys())
    assert_masked(loss, data)
    assert loss_term_names(loss, data) == set(loss_terms(compose(["algo=ppo"]).algo))
    no_entropy = ppo_loss(actor, critic, entropy_coeff=0.0)
    assert loss_term_names(no_entropy, data) == set(loss_terms(compose(["algo=ppo", "algo.entropy_coeff=0"]).algo))


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_sac_losses_mask_finished_egos(request, action):
    env, data = request.getfixturevalue(f"{action}_episode")
    actor, qnet = stochastic_actor(env, CFG), q_network(env, CFG)
    loss = sac_loss(actor, qnet, action_spec(env))
    assert type(loss).__name__ == ("DiscreteSACLoss" if action == "lane" else "SACLoss")
    target_updater(loss, "soft", tau=0.01)
    out = loss(data.clone())
    assert {"loss_actor", "loss_qvalue", "loss_alpha"} <= set(out.keys())
    assert_masked(loss, data)
    assert loss_term_names(loss, data) == set(loss_terms(compose(["algo=sac"]).algo))


def loss_term_names(loss, data) -> set[str]:
    """The terms `loss.weights` may name: what the config check accepts must be what the loss returns."""
    return {k for k in loss(data.clone()).keys() if k.startswith("loss")}


def q_value_term(batch, *, modules):
    """A user term on SAC's critic: the mean Q of the replayed actions (Q(o, a)) or of every
    lane action (Q(o, .)), over live egos."""
    qnet = modules["qnet"]
    q = qnet(batch.select(*qnet.in_keys).copy()).get(qnet.out_keys[0])  # (..., n, 1) or (..., n, actions)
    mask = batch.get(("agents", "mask")).unsqueeze(-1).expand_as(q).to(q.dtype)
    return (q * mask).sum() / mask.sum().clamp_min(1.0)


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_sac_user_terms_get_the_critic_the_optimiser_trains(request, action):
    """SACLoss trains its own re-sampled twin copies of the Q network (qvalue_network_params),
    never the module it was given: a user term's `qnet` must run those, so that its gradient
    reaches parameters in the optimiser, and an optimiser step moves the term."""
    env, data = request.getfixturevalue(f"{action}_episode")
    actor, qnet = stochastic_actor(env, CFG), q_network(env, CFG)
    base = sac_loss(actor, qnet, action_spec(env))
    target_updater(base, "soft", tau=0.01)
    modules = sac_script.term_modules(actor, base)  # what sac.py hands to loss.extra_terms
    terms = terms_from_config([{"target": "test_losses.q_value_term", "weight": 1.0, "name": "q"}], modules)
    loss = ComposedLoss(base, extra=terms)
    optim = torch.optim.Adam(loss.parameters(), lr=0.05)
    optimised = {id(p) for group in optim.param_groups for p in group["params"]}
    trained_q = {id(p) for p in base.qvalue_network_params.values(True, True)}
    assert trained_q <= optimised and not {id(p) for p in qnet.parameters()} & optimised  # the bug's premise

    optim.zero_grad()
    before = loss(data.clone())["loss_q"]
    before.backward()
    reached = {id(p) for p in loss.parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert reached and reached <= trained_q, "the term's gradient must reach SACLoss's trained Q parameters"
    assert all(p.grad is None for p in qnet.parameters())
    grads = base.qvalue_network_params.apply(lambda p: p.grad, filter_empty=True)
    first_twin = grads[0].apply(lambda g: g.abs().sum()).values(True, True)
    assert sum(first_twin) > 0 and sum(grads[1].apply(lambda g: g.abs().sum()).values(True, True)) == 0
    optim.step()
    with torch.no_grad():
        after = loss(data.clone())["loss_q"]
    assert after < before - 1e-3, (before, after)  # gradient descent on mean Q lowers it
    assert modules["qnet"].copies == 2 and "qvalue_network" in repr(modules["qnet"])


def grads(loss, data) -> torch.Tensor:
    for p in loss.parameters():
        p.grad = None
    torch.manual_seed(2)
    loss.total(loss(data.clone())).backward()
    return torch.cat([p.grad.flatten() for p in loss.parameters() if p.grad is not None])


def test_extra_term_and_reweighting_change_the_gradient(lane_episode):
    env, data = lane_episode
    actor, critic = stochastic_actor(env, CFG), state_value_critic(env, CFG)
    base = ppo_loss(actor, critic)
    data = with_log_prob(actor, data)
    with torch.no_grad():
        base.value_estimator(data, params=base.critic_network_params, target_params=base.target_critic_network_params)
    plain = grads(ComposedLoss(base), data)
    bc = ComposedLoss(base, extra=[Term("bc", lambda b: keep_lane_bc(b, modules={"actor": actor}), 0.5)])
    out = bc(data.clone())
    assert "loss_bc" in out.keys() and out["loss_bc"] > 0
    assert not torch.allclose(plain, grads(bc, data))
    reweighted = ComposedLoss(base, weights={"loss_entropy": 10.0})
    assert not torch.allclose(plain, grads(reweighted, data))
    assert torch.allclose(plain, grads(ComposedLoss(base, weights={"loss_entropy": 1.0}), data))
    with pytest.raises(ValueError, match="loss_entopy"):
        ComposedLoss(base, weights={"loss_entopy": 2.0})(data.clone())


def test_terms_from_config_entries(lane_episode):
    env, data = lane_episode
    qnet = q_network(env, CFG)
    base = dqn_loss(greedy_q_policy(env, qnet), action_spec(env))
    terms = terms_from_config([{"target": "marl_drive.losses.examples.keep_lane_bc", "weight": 0.1}], {"qnet": qnet})
    assert terms[0].name == "keep_lane_bc" and terms[0].weight == 0.1
    composed = ComposedLoss(base, extra=terms)
    assert not torch.allclose(grads(ComposedLoss(base), data), grads(composed, data))
    for bad, match in [
        ({"target": "marl_drive.losses.nope"}, "has no 'nope'"),
        ({"target": "no_such_pkg.fn"}, "cannot import"),
        ({"target": "marl_drive.losses.examples.keep_lane_bc", "wieght": 1}, "unknown key"),
    ]:
        with pytest.raises(ValueError, match=match):
            terms_from_config([bad], {"qnet": qnet})
