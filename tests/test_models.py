"""Models: keys and shapes from the env's specs, CNNs for image kinds, shared vs per-ego
parameters, decentralised vs centralised critics. The envs here never reset, so no SUMO runs."""

from __future__ import annotations

import pytest
import torch

import marl_drive
from marl_drive.envs import OBSERVATION_KINDS
from marl_drive.models import (
    CategoricalSampler,
    ModelConfig,
    MultiAgentNet,
    ObservationEncoder,
    collection_policy,
    greedy_q_policy,
    observation_inputs,
    q_network,
    state_value_critic,
    stochastic_actor,
)
from marl_drive.models.encoders import ImageEncoder, symlog

N = 3


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every test here on one torch thread (conftest's one_thread)."""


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
    assert (
        td["agents", "action"].shape
        == env.full_action_spec["agents", "action"].shape[:0] + (5,) + env.full_action_spec["agents", "action"].shape
    )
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


@pytest.mark.parametrize("share", [True, False])
def test_a_continuous_actor_can_start_at_a_chosen_mean_action(share):
    """init_action moves the untrained actor's most likely action (throttle, brake, steering)
    from the box centre to the values given, for every ego; bad values are refused."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = spec_env("continuous")
    td = env.full_observation_spec.rand((256,))

    def mean_action(init):
        torch.manual_seed(0)
        actor = stochastic_actor(env, ModelConfig(hidden=32, share_params=share, init_action=init))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td.clone())["agents", "action"].mean(0)  # (N, 3)

    centre, moved = mean_action(None), mean_action((0.5, 0.05, 0.0))
    assert (centre[:, 1] - 0.5).abs().max() < 0.15  # brake half on: the box centre
    assert (moved[:, 1] < 0.15).all() and (moved[:, 0] - 0.5).abs().max() < 0.15
    assert moved[:, 2].abs().max() < 0.15
    for bad, message in (((0.5, 0.0), "give 3 finite values"), ((0.5, 2.0, 0.0), "outside the action box")):
        with pytest.raises(ValueError, match=message):
            stochastic_actor(env, ModelConfig(hidden=32, share_params=share, init_action=bad))


def test_an_actor_with_a_box_of_its_own_draws_there_and_steps_the_env_inside_its_box():
    """model.action_low=(0, -1, -1): the actor draws brakes in [-1, 1] under
    ("agents", "policy_action"), so its untrained centre brakes not at all; the env gets the
    draw clamped to its box under ("agents", "action"); Q(o, a) reads the actor's draw; bounds
    that do not hold the env's box, or lane actions, are refused."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from marl_drive.models import ToEnvBox, actor_action_key, env_policy
    from marl_drive.models.policies import POLICY_ACTION

    env = spec_env("continuous")
    cfg = ModelConfig(hidden=32, action_low=(0.0, -1.0, -1.0))
    torch.manual_seed(0)
    actor = stochastic_actor(env, cfg)
    assert POLICY_ACTION in actor.out_keys and actor_action_key(env, cfg) == POLICY_ACTION
    assert actor_action_key(env, ModelConfig(hidden=32)) == ("agents", "action")
    policy = collection_policy(actor)
    assert isinstance(policy[-1], ToEnvBox) and isinstance(env_policy(actor)[-1], ToEnvBox)
    td = env.full_observation_spec.rand((512,))
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = policy(td.clone())
    raw, action = out[POLICY_ACTION], out["agents", "action"]
    assert (raw[..., 1] < -0.2).float().mean() > 0.2, "brakes are drawn below the env's bound"
    assert env.full_action_spec["agents", "action"].is_in(action)
    torch.testing.assert_close(action[..., 1], raw[..., 1].clamp_min(0.0))
    torch.testing.assert_close(action[..., [0, 2]], raw[..., [0, 2]])
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        centre = policy(td.clone())["agents", "action"].mean((0, 1))
    assert centre[1] < 0.15 and (centre[0] - 0.5).abs() < 0.15, "the centre drives: throttle, no brake"
    qnet = q_network(env, cfg)
    assert POLICY_ACTION in qnet.in_keys and ("agents", "action") not in qnet.in_keys
    assert qnet(out)["agents", "state_action_value"].shape == (512, N, 1)
    for bad, message in (
        (dict(action_low=(0.0, 0.5, -1.0)), "must hold the env's"),
        (dict(action_high=(1.0, 1.0)), "give 3 finite values"),
    ):
        with pytest.raises(ValueError, match=message):
            stochastic_actor(env, ModelConfig(hidden=32, **bad))
    with pytest.raises(ValueError, match="lane actions have none"):
        stochastic_actor(spec_env("lane"), cfg)


@pytest.mark.parametrize("share", [True, False])
def test_the_collection_sampler_draws_what_the_actor_draws(share):
    """CategoricalSampler (what the collectors step with) gives the actor's actions, log
    probabilities and logits, for the same RNG state, sampling and deterministic; it holds
    the actor's parameters, not copies; other actors are used as they are."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = spec_env()
    actor = stochastic_actor(env, ModelConfig(hidden=32, share_params=share))
    sampler = collection_policy(actor)
    assert isinstance(sampler, CategoricalSampler)
    assert {id(p) for p in sampler.parameters()} == {id(p) for p in actor.parameters()}
    td = sample(env, (64,))
    for kind in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(kind), torch.no_grad():
            torch.manual_seed(7)
            want = actor(td.clone())
            torch.manual_seed(7)
            got = sampler(td.clone())
        for key in (("agents", "action"), ("agents", "action_log_prob"), ("agents", "logits")):
            assert torch.equal(got[key], want[key]), (kind, key)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        drawn = sampler(td.clone())["agents", "action"]
    assert len(drawn.unique()) > 1, "sampling draws more than the most likely action"
    assert (
        collection_policy(stochastic_actor(spec_env("continuous"), ModelConfig(hidden=32))).__class__
        is not CategoricalSampler
    )


def test_symlog_in_place_and_with_gradients_is_sign_times_log1p():
    x = torch.tensor([[0.0, -0.0, 1e-7, -3e-7, 0.5, -0.5, 3.0, -250.0, 1e6, -1e6]])
    expected = torch.sign(x) * torch.log1p(torch.abs(x))
    before = x.clone()
    torch.testing.assert_close(symlog(x), expected)  # observations: one buffer written in place
    assert torch.equal(x, before)  # ... not the input's
    assert symlog(torch.tensor([-3, 0, 2], dtype=torch.int8)).dtype == torch.float32  # integer masks
    y = x.clone().requires_grad_()
    out = symlog(y)
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    torch.testing.assert_close(y.grad[:, 2:], 1.0 / (1.0 + x[:, 2:].abs()))  # d/dx log(1 + |x|) sign(x), x != 0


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


# --------------------------------------------------------------------- one network per ego, vectorised


class OldPerAgent(torch.nn.Module):
    """PerAgent before the networks were stacked (one module per ego in a ModuleList, a loop):
    checkpoints of that layout must still load."""

    def __init__(self, make, n_agents, share_params, event_dims, method="auto"):
        super().__init__()
        self.n_agents, self.share_params, self.event_dims = n_agents, share_params, tuple(event_dims)
        if share_params:
            self.net = make()
        else:
            self.nets = torch.nn.ModuleList(make() for _ in range(n_agents))

    def forward(self, *inputs):
        if self.share_params:
            return self.net(*inputs)
        outs = [
            net(*(x.select(x.ndim - 1 - d, i) for x, d in zip(inputs, self.event_dims, strict=True)))
            for i, net in enumerate(self.nets)
        ]
        return torch.stack(outs, -2)


@pytest.fixture
def old_layout(monkeypatch):
    """Build networks with the old PerAgent inside `with old_layout():`."""
    import contextlib

    from marl_drive.models import multiagent

    @contextlib.contextmanager
    def use():
        with monkeypatch.context() as m:
            m.setattr(multiagent, "PerAgent", OldPerAgent)
            yield

    return use


OBS_SETS = {"vector": None, "image": OBSERVATION_KINDS}
SMALL = dict(hidden=16, depth=2, cnn_channels=4)


def leaves_and_inputs(obs, batch=(2, 3), n=N, seed=0):
    """An env's leaves and inputs (scenes, T, n_agents, ...) from its spec."""
    env = spec_env(observations=OBS_SETS[obs], n=n)
    keys, leaves = observation_inputs(env)
    torch.manual_seed(seed)
    td = env.full_observation_spec.rand(batch)
    return env, keys, leaves, [td[k] for k in keys]


def reference_outputs(copies, inputs, leaves, centralised):
    """N separate shared networks, agent i's output from copy i: every ego's features from
    its own copy's encoder, then copy i's head (on every ego's features when centralised)."""
    n = len(copies)
    event = [len(leaf.shape) for leaf in leaves]
    feats = torch.stack(
        [
            copies[j].encoder.net(*(x.select(x.ndim - 1 - d, j) for x, d in zip(inputs, event, strict=True)))
            for j in range(n)
        ],
        -2,
    )
    outs = []
    for i, net in enumerate(copies):
        own = feats[..., i, :]
        outs.append(net.head.net(torch.cat([own, feats.flatten(-2)], -1) if centralised else own))
    return torch.stack(outs, -2)


@pytest.mark.parametrize("method", ["auto", "vmap"])
@pytest.mark.parametrize("centralised", [False, True], ids=["decentralised", "centralised"])
@pytest.mark.parametrize("obs", ["vector", "image"])
def test_vectorised_independent_networks_match_separate_shared_copies(obs, centralised, method):
    """The stacked per-ego model == N separate copies of the shared network holding the same
    per-ego weights, outputs and gradients, over (scenes, T, n_agents, ...) inputs."""
    _, _, leaves, inputs = leaves_and_inputs(obs)
    torch.manual_seed(1)
    copies = [MultiAgentNet(leaves, 4, N, share_params=True, centralised=centralised, **SMALL) for _ in range(N)]
    net = MultiAgentNet(leaves, 4, N, share_params=False, centralised=centralised, method=method, **SMALL)
    assert net.encoder.method == net.head.method == ("batched" if method == "auto" else "vmap")
    # the stacked layout by hand: encoder.stack.<name> = the copies' encoder.net.<name>, stacked
    stacked = {
        k.replace(".net.", ".stack.", 1): torch.stack([c.state_dict()[k] for c in copies])
        for k in copies[0].state_dict()
    }
    assert set(stacked) == set(net.state_dict())
    net.load_state_dict(stacked)
    out = net(*inputs)
    ref = reference_outputs(copies, inputs, leaves, centralised)
    assert out.shape == (2, 3, N, 4)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    # gradients: the stack's slice i is copy i's gradient
    weights = torch.randn_like(out)
    (out * weights).sum().backward()
    (ref * weights).sum().backward()
    grads = dict(net.named_parameters())
    for name, _ in copies[0].named_parameters():
        expected = torch.stack([dict(c.named_parameters())[name].grad for c in copies])
        torch.testing.assert_close(grads[name.replace(".net.", ".stack.", 1)].grad, expected, rtol=1e-4, atol=1e-5)
    # a batch without leading dims, and one agent's network in the shared layout
    single = [x[0, 0] for x in inputs]
    torch.testing.assert_close(net(*single), out[0, 0], rtol=1e-5, atol=1e-5)
    if not centralised:
        one = MultiAgentNet(leaves, 4, 1, share_params=True, **SMALL)
        one.load_state_dict(net.agent_state_dict(2))  # what a zoo agent of ego_2 holds
        ego_2 = [
            x[(..., slice(2, 3), *([slice(None)] * len(leaf.shape)))] for x, leaf in zip(inputs, leaves, strict=True)
        ]
        torch.testing.assert_close(one(*ego_2)[..., 0, :], out[..., 2, :], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("where", ["layer", "sequential"])
def test_grouped_convolution_matches_one_per_agent(where):
    """Stacked convolutions: one grouped convolution (off the CPU) == agent by agent (the
    CPU's way: through the whole Sequential, or layer by layer), outputs and gradients."""
    from marl_drive.models.multiagent import _StackedConv2d, _StackedConvs

    _, _, leaves, inputs = leaves_and_inputs("image")
    net = MultiAgentNet(leaves, 4, N, share_params=False, **SMALL)
    convs = [m for m in net.modules() if isinstance(m, _StackedConv2d)]
    sequentials = [m for m in net.modules() if isinstance(m, _StackedConvs)]
    assert len(convs) == 9 and len(sequentials) == 3  # three images, three layers each
    outs = []
    for grouped in (None, True):  # None: the CPU's default, agent by agent
        for m in sequentials:
            m.grouped = True if where == "layer" else grouped  # "layer": the Sequential defers to its layers
        for m in convs:
            m.grouped = grouped
        net.zero_grad()
        out = net(*inputs)
        out.square().sum().backward()
        outs.append((out, [p.grad.clone() for p in net.parameters()]))
    (a, grads_a), (b, grads_b) = outs
    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(gb, ga, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("centralised", [False, True], ids=["decentralised", "centralised"])
@pytest.mark.parametrize("obs", ["vector", "image"])
def test_checkpoints_of_the_old_per_agent_layout_still_load(tmp_path, old_layout, obs, centralised):
    env, keys, leaves, inputs = leaves_and_inputs(obs)
    cfg = ModelConfig(share_params=False, centralised_critic=centralised, **SMALL)
    with old_layout():
        old = state_value_critic(env, cfg)
    old_keys = list(old.state_dict())
    assert any(".encoder.nets.2." in k for k in old_keys) and any(".head.nets.0." in k for k in old_keys)
    torch.save(old.state_dict(), tmp_path / "old.pt")
    new = state_value_critic(env, cfg)
    new.load_state_dict(torch.load(tmp_path / "old.pt", weights_only=True))  # strict
    assert not any(".nets." in k for k in new.state_dict())
    td = env.full_observation_spec.rand((2, 3))
    torch.testing.assert_close(
        new(td.clone())["agents", "state_value"], old(td.clone())["agents", "state_value"], rtol=1e-5, atol=1e-5
    )
    # old-layout egos that do not match this network are reported, not stacked
    with old_layout():
        other = state_value_critic(spec_env(observations=OBS_SETS[obs], n=N + 1), cfg)
    with pytest.raises(RuntimeError, match="(?s)Missing key.*stack.*Unexpected key.*nets"):
        new.load_state_dict(other.state_dict())


@pytest.mark.parametrize("obs", ["vector", "image"])
def test_shared_parameters_keep_their_state_dict(old_layout, obs):
    env, keys, leaves, inputs = leaves_and_inputs(obs)
    cfg = ModelConfig(share_params=True, **SMALL)
    with old_layout():
        old = stochastic_actor(env, cfg)
    new = stochastic_actor(env, cfg)
    assert [(k, v.shape) for k, v in new.state_dict().items()] == [(k, v.shape) for k, v in old.state_dict().items()]
    new.load_state_dict(old.state_dict())
    td = env.full_observation_spec.rand((3,))
    torch.testing.assert_close(
        new.module[0](td.clone())["agents", "logits"], old.module[0](td.clone())["agents", "logits"]
    )


def test_per_agent_views_write_through_to_the_stack():
    """`head.nets[i]` (the old ModuleList's place) gives views of the stacked weights."""
    env = spec_env()
    net = state_value_critic(env, ModelConfig(share_params=False, hidden=16)).module
    last = [agent[-1] for agent in net.head.nets]
    assert len(last) == N and type(last[0]) is torch.nn.Linear and last[0].out_features == 1
    with torch.no_grad():
        last[1].weight.zero_()
        last[1].bias.fill_(3.0)
    td = env.full_observation_spec.rand((4,))
    v = net(*(td[k] for k in observation_inputs(env)[0]))
    assert torch.equal(v[:, 1], torch.full((4, 1), 3.0)) and not torch.equal(v[:, 0], v[:, 1])


def transitions_from_specs(env, batch=(6,)):
    td = env.full_observation_spec.rand(batch).update(env.full_action_spec.rand(batch))
    td.update(env.full_done_spec.zero(batch))
    nxt = env.full_observation_spec.rand(batch).update(env.full_reward_spec.rand(batch))
    nxt.update(env.full_done_spec.zero(batch))
    td["next"] = nxt
    td["agents", "mask"] = td["next", "agents", "mask"] = torch.ones(*batch, N, dtype=torch.bool)
    return td


def params_of(loss, name):
    return [p for p in getattr(loss, f"{name}_params").values(True, True) if p.requires_grad]


@pytest.mark.parametrize("algo", ["mappo", "sac", "discrete_sac", "dqn"])
def test_independent_networks_train_in_the_torchrl_losses(algo, tmp_path):
    """Stacked parameters through TorchRL's functionalised losses (the twin Q networks of
    SAC vmapped over their stacked copies, deep-copied targets), an optimiser and torch.save."""
    import copy

    from marl_drive.losses import dqn_loss, ppo_loss, sac_loss, target_updater
    from marl_drive.models.policies import action_spec

    env = spec_env("continuous" if algo == "sac" else "lane")
    cfg = ModelConfig(share_params=False, centralised_critic=algo == "mappo", hidden=16)
    torch.manual_seed(0)
    td = transitions_from_specs(env)
    if algo == "mappo":
        actor, critic = stochastic_actor(env, cfg), state_value_critic(env, cfg)
        loss, trained = ppo_loss(actor, critic), ("actor_network", "critic_network")
        with torch.no_grad():
            actor(td)
    elif algo in ("sac", "discrete_sac"):
        actor, qnet = stochastic_actor(env, cfg), q_network(env, cfg)
        loss, trained = sac_loss(actor, qnet, action_spec(env)), ("actor_network", "qvalue_network")
        updater = target_updater(loss, "soft", tau=0.5)
    else:
        qnet = q_network(env, cfg)
        loss, trained = dqn_loss(greedy_q_policy(env, qnet), action_spec(env)), ("value_network",)
        updater = target_updater(loss, "hard", interval=1)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    before = {name: [p.detach().clone() for p in params_of(loss, name)] for name in trained}
    out = loss(td.clone())
    terms = [k for k, v in out.items() if k.startswith("loss") and v.requires_grad]
    total = sum(out[k] for k in terms)
    assert torch.isfinite(total)
    total.backward()
    for name in trained:
        params = params_of(loss, name)
        assert params and all(p.grad is not None and p.grad.abs().sum() > 0 for p in params), name
        assert all(N in p.shape[:2] for p in params)  # (N, ...), or (twins, N, ...) for SAC's Q nets
    optim.step()
    for name in trained:
        assert all(not torch.equal(a, b) for a, b in zip(before[name], params_of(loss, name), strict=True))
    if algo != "mappo":
        updater.step()
    networks = {name: getattr(loss, name) for name in trained}  # modules holding the stacked parameters
    torch.save({"loss": loss.state_dict(), "networks": networks}, tmp_path / "saved.pt")
    saved = torch.load(tmp_path / "saved.pt", weights_only=False)
    copy.deepcopy(loss).load_state_dict(saved["loss"])
    for name, module in networks.items():
        outs = []
        for net in (module, saved["networks"][name]):
            torch.manual_seed(2)
            outs.append(net(td.clone()))
        for key in module.out_keys:
            torch.testing.assert_close(outs[1].get(key), outs[0].get(key))


@pytest.mark.parametrize("method", ["auto", "vmap"])
def test_stacked_networks_under_an_outer_vmap(method):
    """A per-ego network vmapped over copies of its parameters (as TorchRL runs twin Q nets)
    == each copy on its own, outputs and gradients."""
    from tensordict import TensorDict

    _, _, leaves, inputs = leaves_and_inputs("image", batch=(2,))
    net = MultiAgentNet(leaves, 2, N, share_params=False, centralised=True, method=method, **SMALL)
    params = TensorDict.from_module(net).data
    twins = torch.stack([params, params.apply(lambda x: x + 0.01 * torch.randn_like(x))]).requires_grad_()

    def call(p):
        with p.to_module(net):
            return net(*inputs)

    out = torch.vmap(call)(twins)
    out.square().sum().backward()
    for k in range(2):
        one = twins[k].detach().clone().requires_grad_()
        alone = call(one)
        torch.testing.assert_close(out[k], alone, rtol=1e-5, atol=1e-5)
        alone.square().sum().backward()
        for key, grad in one.grad.items(True, True):
            torch.testing.assert_close(twins.grad[k][key], grad, rtol=1e-4, atol=1e-5)


def test_batched_linear_gradients():
    from marl_drive.models.multiagent import _BatchedLinear

    x, w, b = (torch.randn(*s, dtype=torch.float64, requires_grad=True) for s in ((3, 5, 4), (3, 2, 4), (3, 2)))
    assert torch.autograd.gradcheck(_BatchedLinear.apply, (x, w, b))
    assert torch.autograd.gradcheck(_BatchedLinear.apply, (x, w, None))


def test_an_old_per_ego_optimiser_state_is_refused_with_the_reason(old_layout):
    """Resuming from a checkpoint of per-ego networks saved before they were stacked: the
    networks convert (test above), the Adam state does not, and loading it says so instead of
    torch's size mismatch."""
    from marl_drive.losses import ppo_loss
    from marl_drive.train.updates import Optimisers

    env = spec_env()
    cfg = ModelConfig(share_params=False, **{k: v for k, v in SMALL.items() if k != "cnn_channels"})

    def optimisers():
        loss = ppo_loss(stochastic_actor(env, cfg), state_value_critic(env, cfg))
        opt = Optimisers.for_loss(loss, {}, lr=1e-3, max_grad_norm=1.0)
        total = sum(p.sum() for p in loss.parameters())
        opt.step(total)  # one step, so that Adam has moments to save
        return opt

    with old_layout():
        old = optimisers().state_dict()
    new = optimisers()
    new.load_state_dict(new.state_dict())  # the same layout loads
    with pytest.raises(ValueError, match="before per-ego networks were stacked"):
        new.load_state_dict(old)


@pytest.mark.parametrize("live_mask", [False, True], ids=["no_mask", "live_mask"])
@pytest.mark.parametrize("depth", [1, 2])
def test_the_shared_centralised_head_is_the_head_on_own_everyones_and_mask_features(live_mask, depth):
    """The shared centralised head multiplies the blocks its agents share once per scene; its
    outputs and gradients are those of its MLP on the concatenated [own, everyone, mask] input."""
    _, _, leaves, inputs = leaves_and_inputs("vector", n=5)
    torch.manual_seed(3)
    net = MultiAgentNet(leaves, 2, 5, share_params=True, centralised=True, live_mask=live_mask, hidden=16, depth=depth)
    mask = torch.rand(inputs[0].shape[: inputs[0].ndim - len(leaves[0].shape)]) > 0.4  # (scenes, T, n)
    args = (*inputs, mask) if live_mask else tuple(inputs)
    out = net(*args)
    feats = net.encoder(*inputs)  # (scenes, T, n, F)
    live = mask.float() if live_mask else torch.ones(feats.shape[:-1])
    shown = feats * live.unsqueeze(-1)
    parts = [feats, shown.flatten(-2).unsqueeze(-2).expand(*feats.shape[:-1], -1)]
    if live_mask:
        parts.append(live.unsqueeze(-2).expand(*feats.shape[:-1], -1))
    ref = net.head.net(torch.cat(parts, -1))
    assert out.shape == (*feats.shape[:-1], 2)
    torch.testing.assert_close(out, ref)
    params = list(net.parameters())
    for got, want in zip(
        torch.autograd.grad((out * torch.arange(2.0)).sum(), params),
        torch.autograd.grad((ref * torch.arange(2.0)).sum(), params),
        strict=True,
    ):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
