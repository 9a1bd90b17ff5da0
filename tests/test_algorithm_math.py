"""The arithmetic of the losses, on small hand-built batches with hand-computed answers.

test_train_algorithms.py shows that training moves the parameters; a wrong sign, target or
mask would pass it. Here each loss comes from the project's builders (marl_drive.losses),
keyed to the ("agents", ...) group and masked by ("agents", "mask"), and is fed a
TensorDict written out by hand. Where the answer must be exact, the networks are tiny
modules with known outputs (a Q or V that is linear in the first ego feature x); elsewhere
they are the project's own networks built from an env's specs (no SUMO is started).
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

import marl_drive
from marl_drive.losses import dqn_loss, ppo_loss, sac_loss
from marl_drive.models import ModelConfig, MultiAgentNet, greedy_q_policy, state_value_critic, stochastic_actor
from marl_drive.models.policies import action_spec

GAMMA, LMBDA = 0.9, 0.8
EGO = ("agents", "observation", "ego")
CFG = ModelConfig(hidden=16)


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every test here on one torch thread (conftest's one_thread)."""


# the tests set the target parameters by hand, with no target updater
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


_SPEC_ENVS: dict = {}


def spec_env(action: str = "lane", n_agents: int = 2):
    """A closed TorchRL env: its specs build networks and batches; SUMO never starts."""
    key = (action, n_agents)
    if key not in _SPEC_ENVS:
        env = marl_drive.make_torchrl_env("merge", n_agents=n_agents, action=action, seed=0)
        env.close()
        _SPEC_ENVS[key] = env
    return _SPEC_ENVS[key]


# ------------------------------------------------------------------------ hand-built batches


def ego_obs(x) -> torch.Tensor:
    """Ego features with x in column 0 and zeros elsewhere: (*B, N) -> (*B, N, 12)."""
    x = torch.as_tensor(x, dtype=torch.float32)
    out = torch.zeros(*x.shape, 12)
    out[..., 0] = x
    return out


def flags(values) -> torch.Tensor:
    return torch.as_tensor(values, dtype=torch.bool).unsqueeze(-1)  # (*B, N, 1)


def transitions(
    x, next_x, reward, *, terminated, truncated, mask=None, action=None, obs=None, next_obs=None
) -> TensorDict:
    """A batch of (*B) transitions of N egos laid out as the TorchRL env writes them.

    x / next_x: the ego feature x at the step and after it, (*B, N); reward, terminated,
    truncated: (*B, N); mask: live during the step (default: everyone). `obs` / `next_obs`
    (full observation TensorDicts) replace the ego-only observations."""
    reward = torch.as_tensor(reward, dtype=torch.float32)
    shape = tuple(reward.shape)
    batch = shape[:-1]
    term, trunc = flags(terminated), flags(truncated)
    mask = torch.ones(shape, dtype=torch.bool) if mask is None else torch.as_tensor(mask, dtype=torch.bool)
    action = torch.zeros(shape, dtype=torch.long) if action is None else torch.as_tensor(action)
    obs = TensorDict({"ego": ego_obs(x)}, shape) if obs is None else obs
    next_obs = TensorDict({"ego": ego_obs(next_x)}, shape) if next_obs is None else next_obs
    done = term | trunc
    over = done.all(-2)
    next_mask = mask & ~done.squeeze(-1)
    return TensorDict(
        {
            # observed: the slots holding an observation (the env's rule: live during the step)
            "agents": TensorDict({"observation": obs, "action": action, "mask": mask, "observed": mask}, shape),
            "done": torch.zeros(*batch, 1, dtype=torch.bool),
            "terminated": torch.zeros(*batch, 1, dtype=torch.bool),
            "next": TensorDict(
                {
                    "agents": TensorDict(
                        {
                            "observation": next_obs,
                            "reward": reward.unsqueeze(-1),
                            "done": done,
                            "terminated": term,
                            "truncated": trunc,
                            "mask": next_mask,
                            "observed": mask,  # a finished ego's final observation is in "next"
                        },
                        shape,
                    ),
                    "done": over,
                    "terminated": over & term.all(-2),
                    "truncated": over & ~term.all(-2),
                },
                batch,
            ),
        },
        batch,
    )


# ------------------------------------------------------------------------ networks with known outputs


class LinearInX(nn.Module):
    """out = bias + slope * x, x the first ego feature: (*B, N, 12) -> (*B, N, k)."""

    def __init__(self, k: int):
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(k))
        self.slope = nn.Parameter(torch.zeros(k))

    def forward(self, ego, *ignored):
        return self.bias + self.slope * ego[..., :1]


def set_params(params, **values) -> None:
    """Write `values` (by leaf name: bias=..., slope=...) into a loss's parameter TensorDict
    (online or target; for twin Q nets the leaves carry a leading net dimension)."""
    for name, value in values.items():
        keys = [k for k in params.keys(include_nested=True, leaves_only=True) if k[-1] == name]
        assert len(keys) == 1, (name, keys)
        leaf = params.get(keys[0])
        leaf.data.copy_(torch.as_tensor(value, dtype=leaf.dtype).expand_as(leaf))


def q_of_x(k: int = 4, out=("agents", "action_value"), with_action: bool = False) -> TensorDictModule:
    in_keys = [EGO, ("agents", "action")] if with_action else [EGO]
    return TensorDictModule(LinearInX(k), in_keys=in_keys, out_keys=[out])


def value_of_x() -> TensorDictModule:
    """V(o) = x: the critic's value is the first ego feature."""
    module = LinearInX(1)
    module.slope.data.fill_(1.0)
    return TensorDictModule(module, in_keys=[EGO], out_keys=[("agents", "state_value")])


def multiagent_net(module) -> MultiAgentNet:
    nets = [m for m in module.modules() if isinstance(m, MultiAgentNet)]
    assert len(nets) == 1
    return nets[0]


def set_actor_output(actor, bias_per_ego) -> None:
    """Make the project's actor ignore its input: last layer weight 0, bias given per ego
    (one row per ego for per-ego networks, a single row for a shared one)."""
    head = multiagent_net(actor).head
    lasts = [head.net[-1]] if head.share_params else [net[-1] for net in head.nets]
    assert len(lasts) == len(bias_per_ego)
    with torch.no_grad():
        for layer, bias in zip(lasts, bias_per_ego, strict=True):
            layer.weight.zero_()
            layer.bias.copy_(torch.as_tensor(bias, dtype=layer.bias.dtype))


def full_obs(env, batch, seed: int = 0) -> TensorDict:
    torch.manual_seed(seed)
    return env.full_observation_spec["agents", "observation"].rand(torch.Size(batch))


# ------------------------------------------------------------------------ DQN

# online Q(x) = [x, 1, 0, 0], target Q(x) = [1 + x, 2, 3, 0]
Q_ONLINE = dict(bias=[0.0, 1.0, 0.0, 0.0], slope=[1.0, 0.0, 0.0, 0.0])
Q_TARGET = dict(bias=[1.0, 2.0, 3.0, 0.0], slope=[1.0, 0.0, 0.0, 0.0])


def q_online(x):
    return [x, 1.0, 0.0, 0.0]


def q_target(x):
    return [1.0 + x, 2.0, 3.0, 0.0]


def dqn_with_known_q(double: bool):
    env = spec_env("lane")
    qnet = q_of_x()
    set_params(TensorDict.from_module(qnet), **Q_ONLINE)
    loss = dqn_loss(greedy_q_policy(env, qnet), action_spec(env), gamma=GAMMA, double_dqn=double, loss_function="l2")
    set_params(loss.target_value_network_params, **Q_TARGET)
    return loss


def dqn_targets(loss, batch) -> torch.Tensor:
    """The TD targets the loss regressed onto: it writes (pred - target)^2 as "td_error";
    pred is 100 (x = 100, action 0) and every target is far below it."""
    batch = batch.clone()
    out = loss(batch)
    return 100.0 - batch["td_error"].squeeze(-1).sqrt(), out["loss"]


def hand_dqn_target(r, next_x, terminated, double: bool) -> float:
    if terminated:
        return r
    if double:  # the online network picks the action, the target network scores it
        online = q_online(next_x)
        return r + GAMMA * q_target(next_x)[online.index(max(online))]
    return r + GAMMA * max(q_target(next_x))


DQN_CASES = dict(  # 2 transitions x 2 egos
    next_x=[[0.5, 3.0], [0.25, 0.5]],
    reward=[[1.0, 0.0], [-1.0, 0.5]],
    terminated=[[False, False], [True, False]],
    mask=[[True, True], [True, False]],
)


@pytest.mark.parametrize("double", [True, False], ids=["double_dqn", "dqn"])
def test_dqn_target_is_hand_computed(double):
    loss = dqn_with_known_q(double)
    batch = transitions(
        torch.full((2, 2), 100.0),
        DQN_CASES["next_x"],
        DQN_CASES["reward"],
        terminated=DQN_CASES["terminated"],
        truncated=[[False, False], [False, False]],
        mask=DQN_CASES["mask"],
    )
    targets, value = dqn_targets(loss, batch)
    expected = torch.tensor(
        [
            [hand_dqn_target(r, x, t, double) for r, x, t in zip(*rows, strict=True)]
            for rows in zip(DQN_CASES["reward"], DQN_CASES["next_x"], DQN_CASES["terminated"], strict=True)
        ]
    )
    # double: [[1 + .9 * 2, .9 * 4], [-1, .5 + .9 * 2]]; plain: [[1 + .9 * 3, .9 * 4], [-1, .5 + .9 * 3]]
    by_hand = [[2.8, 3.6], [-1.0, 2.3]] if double else [[3.7, 3.6], [-1.0, 3.2]]
    torch.testing.assert_close(expected, torch.tensor(by_hand))
    torch.testing.assert_close(targets, expected, atol=1e-4, rtol=0)
    # the l2 loss is the mean over the three live egos only (ego 1 of transition 1 is masked)
    live = torch.tensor(DQN_CASES["mask"])
    assert float(value.detach()) == pytest.approx(float(((100.0 - expected[live]) ** 2).mean()), rel=1e-5)


def test_double_dqn_differs_from_dqn_exactly_where_the_argmaxes_differ():
    batch = transitions(
        torch.full((2, 2), 100.0),
        DQN_CASES["next_x"],
        DQN_CASES["reward"],
        terminated=DQN_CASES["terminated"],
        truncated=[[False, False], [False, False]],
        mask=DQN_CASES["mask"],
    )
    double, _ = dqn_targets(dqn_with_known_q(True), batch)
    plain, _ = dqn_targets(dqn_with_known_q(False), batch)
    # x' = 0.5: online argmax 1 (Q_target 2), target argmax 2 (3): double is lower by gamma * 1
    # x' = 3: both argmaxes are 0: equal; terminated: no bootstrap in either
    differs = torch.tensor([[True, False], [False, True]])
    assert torch.equal((plain - double).abs() > 1e-4, differs)
    torch.testing.assert_close((plain - double)[differs], torch.full((2,), GAMMA * 1.0), atol=1e-4, rtol=0)
    assert torch.all(double <= plain + 1e-5)  # double DQN never scores above the max


# ------------------------------------------------------------------------ TD(0) and GAE at episode ends


@pytest.mark.parametrize("double", [True, False], ids=["double_dqn", "dqn"])
def test_td0_truncated_ego_bootstraps_from_its_final_observation_terminated_does_not(double):
    loss = dqn_with_known_q(double)
    # both egos end this step with the same final observation x' = 2 and reward 0.5:
    # ego 0 at the time limit (truncated), ego 1 in a collision (terminated)
    batch = transitions(
        [[100.0, 100.0]], [[2.0, 2.0]], [[0.5, 0.5]], terminated=[[False, True]], truncated=[[True, False]]
    )
    targets, _ = dqn_targets(loss, batch)
    # Q_online(2) = [2, 1, 0, 0] -> action 0; Q_target(2) = [3, 2, 3, 0]: 3 either way
    torch.testing.assert_close(targets, torch.tensor([[0.5 + GAMMA * 3.0, 0.5]]), atol=1e-4, rtol=0)


def ppo_with_value_of_x():
    return ppo_loss(stochastic_actor(spec_env("lane"), CFG), value_of_x(), gamma=GAMMA, lmbda=LMBDA)


def run_gae(loss, batch):
    batch = batch.clone()
    with torch.no_grad():
        loss.value_estimator(batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
    return batch["agents", "advantage"].squeeze(-1), batch["agents", "value_target"].squeeze(-1)


def test_gae_bootstraps_truncated_egos_from_the_final_observation_and_runs_along_time():
    """Three steps, two egos, V(o) = x. Ego 0 is truncated at step 1 (time limit): its next
    observation there is the real final one (x' = 3), while the root observation of step 2 is
    the new episode's (x = 5). Ego 1 collides at step 0 (terminated), is masked at step 1
    (zeros, dones held) and lives again after the reset."""
    x = [[1.0, 4.0], [2.0, 0.0], [5.0, 8.0]]
    next_x = [[2.0, 9.0], [3.0, 0.0], [6.0, 2.0]]
    reward = [[0.5, -1.0], [0.25, 0.0], [1.0, 0.5]]
    batch = transitions(
        x,
        next_x,
        reward,
        terminated=[[False, True], [False, True], [False, False]],
        truncated=[[False, False], [True, False], [False, False]],
        mask=[[True, True], [True, False], [True, True]],
    )
    adv, target = run_gae(ppo_with_value_of_x(), batch)

    g, gl = GAMMA, GAMMA * LMBDA
    d0 = [0.5 + g * 2.0 - 1.0, 0.25 + g * 3.0 - 2.0, 1.0 + g * 6.0 - 5.0]  # ego 0: 1.3, 0.95, 1.4
    ego0 = [d0[0] + gl * d0[1], d0[1], d0[2]]  # the episode boundary after step 1 stops the sum
    d1 = [-1.0 - 4.0, 0.0, 0.5 + g * 2.0 - 8.0]  # ego 1: no bootstrap from x' = 9 after the crash
    ego1 = [d1[0], d1[1], d1[2]]
    expected = torch.tensor([ego0, ego1]).T
    assert expected[:, 0].tolist() == pytest.approx([1.3 + 0.72 * 0.95, 0.95, 1.4])
    torch.testing.assert_close(adv, expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(target, expected + torch.tensor(x), atol=1e-5, rtol=0)
    # the wrong alternatives give other numbers: bootstrapping ego 0 from the reset
    # observation (5) instead of its final one (3), or ego 1 from its final observation
    assert abs(float(adv[1, 0]) - (0.25 + g * 5.0 - 2.0)) > 1.0
    assert abs(float(adv[0, 1]) - (-1.0 + g * 9.0 - 4.0)) > 1.0


def project_batch(env, mask, terminated, seed=0):
    """T steps of N egos with the project's full observations; dead slots as the env writes
    them (zero observations, zero reward, dones held)."""
    mask = torch.as_tensor(mask)
    T, N = mask.shape
    obs, next_obs = full_obs(env, (T,), seed), full_obs(env, (T,), seed + 1)
    dead = ~mask
    obs[dead] = 0
    next_obs[dead] = 0
    torch.manual_seed(seed + 2)
    reward = torch.randn(T, N) * dead.logical_not()
    term = torch.as_tensor(terminated)
    return transitions(
        None, None, reward, terminated=term, truncated=torch.zeros_like(term), mask=mask, obs=obs, next_obs=next_obs
    )


def perturb_dead_slots(batch) -> TensorDict:
    """Big rewards, odd observations and so odd values in the masked slots, before GAE."""
    out = batch.clone()
    dead = ~out["agents", "mask"]
    out["next", "agents", "reward"][dead] = 1000.0
    for root in ((), ("next",)):
        observation = out.get((*root, "agents", "observation"))
        for key in observation.keys(include_nested=True, leaves_only=True):
            leaf = observation.get(key)
            leaf[dead] = (
                torch.full_like(leaf[dead], 37) if leaf.dtype.is_floating_point else torch.ones_like(leaf[dead])
            )
    return out


@pytest.mark.parametrize("centralised", [False, True], ids=["ippo", "mappo"])
@pytest.mark.parametrize("share", [True, False], ids=["shared", "per_ego"])
def test_gae_ignores_masked_slots(share, centralised):
    """Nothing in a finished ego's slot reaches a live ego's advantage or value target, also
    under MAPPO, whose critic reads every ego's slot (it sees the mask and zeroes the rest)."""
    env = spec_env("lane", 3)
    cfg = ModelConfig(hidden=16, share_params=share, centralised_critic=centralised)
    loss = ppo_loss(stochastic_actor(env, cfg), state_value_critic(env, cfg), gamma=GAMMA, lmbda=LMBDA)
    # 5 steps of 3 egos: ego 2 crashes at step 0, ego 1 at step 2, ego 0 lives throughout
    mask = [[True, True, True], [True, True, False], [True, True, False], [True, False, False], [True, False, False]]
    terminated = [
        [False, False, True],
        [False, False, True],
        [False, True, True],
        [False, True, True],
        [False, True, True],
    ]
    batch = project_batch(env, mask, terminated)
    live = batch["agents", "mask"]
    adv, target = run_gae(loss, batch)
    adv2, target2 = run_gae(loss, perturb_dead_slots(batch))
    torch.testing.assert_close(adv2[live], adv[live], atol=1e-6, rtol=0)
    torch.testing.assert_close(target2[live], target[live], atol=1e-6, rtol=0)
    assert (adv2[~live] - adv[~live]).abs().min() > 1.0, "the perturbation reached GAE's inputs"


# ------------------------------------------------------------------------ MAPPO


@pytest.mark.parametrize("share", [True, False], ids=["shared", "per_ego"])
def test_mappo_critic_sees_the_other_egos_and_ippo_does_not(share):
    from marl_drive.train import compose
    from marl_drive.train.common import model_config

    env = spec_env("lane", 3)
    cfgs = {algo: compose([f"algo={algo}", "model=small", f"model.share_params={share}"]) for algo in ("mappo", "ppo")}
    # built the way the training script builds it (ppo.main)
    critics = {
        algo: state_value_critic(env, model_config(c, centralised_critic=c.algo.centralised_critic))
        for algo, c in cfgs.items()
    }
    obs = full_obs(env, (4,))
    moved = obs.clone()
    moved["ego"][:, 1] += 3.0  # only ego 1's own features change

    def values(critic, o):
        live = torch.ones(4, 3, dtype=torch.bool)
        td = TensorDict({"agents": TensorDict({"observation": o, "mask": live, "observed": live}, [4, 3])}, [4])
        with torch.no_grad():
            return critic(td)["agents", "state_value"].squeeze(-1)  # (4, 3)

    for algo, critic in critics.items():
        before, after = values(critic, obs), values(critic, moved)
        assert (after[:, 1] - before[:, 1]).abs().min() > 1e-4, algo  # its own value moves
        others = (after[:, [0, 2]] - before[:, [0, 2]]).abs()
        if algo == "mappo":
            assert others.min() > 1e-4, "the centralised critic's value of ego 0 and 2 must depend on ego 1"
        else:
            assert others.max() == 0.0, "IPPO's critic reads each ego's own observation only"

    # and so ego 0's advantage depends on ego 1's observation under MAPPO
    loss = ppo_loss(stochastic_actor(env, CFG), critics["mappo"], gamma=GAMMA, lmbda=LMBDA)
    batch = project_batch(env, torch.ones(4, 3, dtype=torch.bool), torch.zeros(4, 3, dtype=torch.bool))
    shifted = batch.clone()
    shifted["agents", "observation", "ego"][:, 1] += 3.0
    shifted["next", "agents", "observation", "ego"][:, 1] += 3.0
    adv, _ = run_gae(loss, batch)
    adv2, _ = run_gae(loss, shifted)
    assert (adv2[:, 0] - adv[:, 0]).abs().min() > 1e-5


@pytest.mark.parametrize("share", [True, False], ids=["shared", "per_ego"])
def test_mappo_critic_reads_which_egos_are_live_not_a_finished_egos_slot(share):
    env = spec_env("lane", 3)
    critic = state_value_critic(env, ModelConfig(hidden=16, share_params=share, centralised_critic=True))
    obs = full_obs(env, (4,))
    live = torch.tensor([True, True, False]).expand(4, 3)

    def values(o, mask):
        td = TensorDict({"agents": TensorDict({"observation": o, "observed": mask}, [4, 3])}, [4])
        with torch.no_grad():
            return critic(td)["agents", "state_value"].squeeze(-1)

    before = values(obs, live)
    odd = obs.clone()
    odd["ego"][:, 2] += 5.0  # ego 2 has finished: whatever its slot holds
    torch.testing.assert_close(values(odd, live)[:, :2], before[:, :2], atol=0, rtol=0)
    everyone = values(obs, torch.ones(4, 3, dtype=torch.bool))  # ego 2 live: its observation counts
    assert (everyone[:, :2] - before[:, :2]).abs().min() > 1e-5


def test_a_centralised_critic_on_an_env_without_observed_slots_is_a_clear_error():
    env = marl_drive.make_torchrl_env("merge", n_agents=3, seed=0)  # its own: spec_env's are shared
    env.close()
    del env.observation_spec["agents", "observed"]
    with pytest.raises(ValueError, match="reads \\('agents', 'observed'\\).*this env has none"):
        state_value_critic(env, ModelConfig(hidden=16, centralised_critic=True))
    state_value_critic(env, ModelConfig(hidden=16))  # a decentralised critic does not need it


def test_resuming_a_centralised_critic_saved_before_the_live_mask_is_refused_clearly():
    """A MAPPO loss saved when the critic's head had no mask inputs: resuming names the
    layer and says that the actor still loads but training does not resume."""
    from tensordict.nn import TensorDictModule

    from marl_drive.models.multiagent import MultiAgentNet
    from marl_drive.models.policies import observation_inputs
    from marl_drive.train.checkpoints import load_module_state

    env = spec_env("lane", 3)
    keys, leaves = observation_inputs(env)
    for share in (True, False):
        cfg = ModelConfig(hidden=16, share_params=share, centralised_critic=True)
        old_net = MultiAgentNet(leaves, 1, 3, share_params=share, centralised=True, hidden=16)
        old_critic = TensorDictModule(old_net, in_keys=keys, out_keys=[("agents", "state_value")])
        old = ppo_loss(stochastic_actor(env, cfg), old_critic, gamma=GAMMA, lmbda=LMBDA)
        new = ppo_loss(stochastic_actor(env, cfg), state_value_critic(env, cfg), gamma=GAMMA, lmbda=LMBDA)
        with pytest.raises(ValueError, match="head.*its actor still loads for evaluation"):
            load_module_state(new, old.state_dict())
        load_module_state(new, new.state_dict())  # the same layout loads


# ------------------------------------------------------------------------ SAC: twin Q minimum


def hand_twin(x, q0, q1):
    """min over the two target nets, element-wise: q_i = (bias, slope)."""
    return min(q0[0] + q0[1] * x, q1[0] + q1[1] * x)


def sac_with_known_q(action: str, target_nets, n_actions: int = 4):
    """SAC loss (continuous or discrete) from the builder; both online Q nets output 100, the
    two target nets are (bias, slope) pairs in x."""
    env = spec_env(action)
    discrete = action == "lane"
    qnet = q_of_x(
        n_actions if discrete else 1,
        ("agents", "action_value") if discrete else ("agents", "state_action_value"),
        with_action=not discrete,
    )
    torch.manual_seed(0)
    actor = stochastic_actor(env, CFG)
    loss = sac_loss(actor, qnet, action_spec(env), gamma=GAMMA)
    set_params(loss.qvalue_network_params, bias=100.0, slope=0.0)
    (b0, s0), (b1, s1) = target_nets
    k = n_actions if discrete else 1
    set_params(
        loss.target_qvalue_network_params,
        bias=torch.tensor([[b0] * k, [b1] * k], dtype=torch.float32),
        slope=torch.tensor([[s0] * k, [s1] * k], dtype=torch.float32),
    )
    return env, actor, loss


def sac_targets(loss, batch, seed=0):
    """The TD targets: the loss writes max over nets of |pred - target| as "td_error", and
    every pred is 100, far above every target."""
    batch = batch.clone()
    torch.manual_seed(seed)  # the same next-action samples for every call (continuous SAC)
    loss(batch)
    return 100.0 - batch["td_error"]


SAC_X = [[0.5, 4.0], [2.0, 6.0]]  # the next observations' x: below and above 3
SAC_REWARD = [[1.0, -0.5], [0.25, 2.0]]
SAC_TERM = [[False, False], [False, True]]
SAC_TRUNC = [[False, True], [False, False]]  # ego 1 truncated at step 0: it bootstraps


def sac_batch(env):
    obs, next_obs = full_obs(env, (2,), 0), full_obs(env, (2,), 1)
    next_obs["ego"][..., 0] = torch.tensor(SAC_X)
    action = env.full_action_spec["agents", "action"].rand(torch.Size([2]))
    return transitions(
        None, None, SAC_REWARD, terminated=SAC_TERM, truncated=SAC_TRUNC, obs=obs, next_obs=next_obs, action=action
    )


def test_continuous_sac_target_takes_the_minimum_of_the_twin_target_qs():
    """target = r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' sampled.
    Against twin target nets that are both 0, the sampled entropy term cancels:
    target - target_0 = gamma (1 - terminated) min(Q'_0, Q'_1), here min(x', 3)."""
    env = spec_env("continuous")
    batch = sac_batch(env)
    zero = sac_targets(sac_with_known_q("continuous", [(0.0, 0.0), (0.0, 0.0)])[2], batch)
    twin = [(0.0, 1.0), (3.0, 0.0)]  # Q'_0 = x', Q'_1 = 3
    live = ~torch.tensor(SAC_TERM)
    expected = torch.tensor(
        [
            [GAMMA * hand_twin(x, *twin) if not t else 0.0 for x, t in zip(xs, ts, strict=True)]
            for xs, ts in zip(SAC_X, SAC_TERM, strict=True)
        ]
    )
    torch.testing.assert_close(expected, torch.tensor([[0.45, 2.7], [1.8, 0.0]]))
    for nets in (twin, twin[::-1]):  # which net is the minimum does not matter, nor their order
        got = sac_targets(sac_with_known_q("continuous", nets)[2], batch) - zero
        torch.testing.assert_close(got, expected, atol=1e-4, rtol=0)
    # a terminated ego's target is its reward alone
    torch.testing.assert_close(zero[~live], torch.tensor(SAC_REWARD)[~live], atol=1e-4, rtol=0)


def test_discrete_sac_target_is_the_policy_expectation_of_the_twin_minimum():
    """target = r + gamma (1 - terminated) sum_a pi(a|s') (min_i Q'_i(s', a) - alpha log pi(a|s'))."""
    twin = [(0.0, 1.0), (3.0, 0.0)]
    env, actor, loss = sac_with_known_q("lane", twin)
    batch = sac_batch(env)
    got = sac_targets(loss, batch)
    with torch.no_grad():
        probs = actor.get_dist(batch["next"].clone()).probs  # (2, 2, 4): pi(.|s')
    alpha = float(loss.log_alpha.exp())
    assert alpha == pytest.approx(1.0)
    expected = torch.zeros(2, 2)
    for b in range(2):
        for i in range(2):
            soft_v = sum(float(p) * (hand_twin(SAC_X[b][i], *twin) - alpha * math.log(float(p))) for p in probs[b, i])
            expected[b, i] = SAC_REWARD[b][i] + (0.0 if SAC_TERM[b][i] else GAMMA * soft_v)
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=0)
    # taking the mean or the max of the twins would give other targets
    for other in (lambda a, b: (a + b) / 2, max):
        wrong = SAC_REWARD[0][0] + GAMMA * sum(
            float(p) * (other(SAC_X[0][0], 3.0) - alpha * math.log(float(p))) for p in probs[0, 0]
        )
        assert abs(wrong - float(got[0, 0])) > 0.1


# ------------------------------------------------------------------------ SAC: the temperature


def alpha_step(loss, batch, seed=0):
    """One Adam step on the whole loss (as the training script does); returns the gradient
    of loss_alpha with respect to log_alpha, the outputs and alpha before and after."""
    assert any(p is loss.log_alpha for p in loss.parameters()), "log_alpha must be trained"
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    torch.manual_seed(seed)
    out = loss(batch.clone())
    (grad,) = torch.autograd.grad(out["loss_alpha"], loss.log_alpha, retain_graph=True)
    before = float(loss.log_alpha.exp())
    optim.zero_grad()
    sum(v for k, v in out.items() if k.startswith("loss")).backward()
    optim.step()
    return float(grad), out, before, float(loss.log_alpha.exp())


@pytest.mark.parametrize("regime", ["narrow", "wide"])
def test_continuous_sac_alpha_moves_toward_the_target_entropy(regime):
    env = spec_env("continuous")
    torch.manual_seed(0)
    actor = stochastic_actor(env, CFG)
    # loc 0; scale parameter -20 (scale ~1e-4, entropy far below -3) or 0 (scale 1, above)
    scale = -20.0 if regime == "narrow" else 0.0
    set_actor_output(actor, [[0.0, 0.0, 0.0, scale, scale, scale]])
    loss = sac_loss(actor, q_of_x(1, ("agents", "state_action_value"), with_action=True), action_spec(env), gamma=GAMMA)
    target_entropy = float(loss.target_entropy)
    assert target_entropy == -3.0  # minus the action dimension
    grad, out, before, after = alpha_step(loss, sac_batch(env))
    entropy = float(out["entropy"])  # -mean log pi of the sampled actions (every slot is live)
    assert (entropy < target_entropy) if regime == "narrow" else (entropy > target_entropy), entropy
    # d loss_alpha / d log_alpha = -(mean log pi + target entropy) = entropy - target entropy
    assert grad == pytest.approx(entropy - target_entropy, rel=1e-4, abs=1e-5)
    assert (after > before) if regime == "narrow" else (after < before), (regime, before, after)


def entropy_of_logits(logits) -> float:
    p = torch.tensor(logits).softmax(-1)
    return float(-(p * p.log()).sum())


PEAKED, UNIFORM = [6.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "live, grows",
    [
        ([True, True], True),  # mean of a peaked ego (entropy 0.06) and a uniform one (log 4): below target
        ([True, False], True),  # only the peaked ego counts: alpha grows
        ([False, True], False),  # only the uniform ego counts: entropy log 4 > 0.98 log 4, alpha shrinks
    ],
    ids=["both", "peaked_only", "uniform_only"],
)
def test_discrete_sac_alpha_moves_toward_the_target_entropy_over_live_egos(live, grows):
    env = spec_env("lane")
    torch.manual_seed(0)
    actor = stochastic_actor(env, ModelConfig(hidden=16, share_params=False))
    set_actor_output(actor, [PEAKED, UNIFORM])  # ego 0 nearly deterministic, ego 1 uniform
    loss = sac_loss(actor, q_of_x(4), action_spec(env), gamma=GAMMA)
    target_entropy = float(loss.target_entropy)
    assert target_entropy == pytest.approx(0.98 * math.log(4))
    batch = sac_batch(env)
    batch["agents", "mask"] = torch.tensor([live, live])
    grad, out, before, after = alpha_step(loss, batch)
    entropies = [entropy_of_logits(PEAKED), entropy_of_logits(UNIFORM)]
    assert entropies[1] == pytest.approx(math.log(4))
    mean_live = sum(h for h, keep in zip(entropies, live, strict=True) if keep) / sum(live)
    # d loss_alpha / d log_alpha = mean over live egos of (entropy - target entropy), exactly
    assert grad == pytest.approx(mean_live - target_entropy, rel=1e-4, abs=1e-6)
    assert (after > before) == grows and after != before, (live, before, after)


@pytest.mark.parametrize("logits, grows", [(PEAKED, True), (UNIFORM, False)], ids=["peaked", "uniform"])
def test_discrete_sac_holds_a_chosen_target_entropy(logits, grows):
    """algo.target_entropy: the temperature moves toward that entropy, not TorchRL's 0.98 ln 4."""
    env = spec_env("lane")
    torch.manual_seed(0)
    actor = stochastic_actor(env, ModelConfig(hidden=16, share_params=False))
    set_actor_output(actor, [logits, logits])
    loss = sac_loss(actor, q_of_x(4), action_spec(env), gamma=GAMMA, target_entropy=0.5)
    assert float(loss.target_entropy) == pytest.approx(0.5)
    grad, out, before, after = alpha_step(loss, sac_batch(env))
    assert grad == pytest.approx(entropy_of_logits(logits) - 0.5, rel=1e-4, abs=1e-6)
    assert (after > before) == grows and after != before


def test_target_entropy_is_checked_against_the_lane_actions():
    from marl_drive.train.config import ConfigError, compose

    assert compose(["algo=sac", "algo.target_entropy=0.4"]).algo.target_entropy == 0.4
    with pytest.raises(ConfigError, match="ln\\(4\\)"):
        compose(["algo=sac", "algo.target_entropy=1.5"])
    assert compose(["algo=sac", "env.action=continuous", "algo.target_entropy=-1.5"]).algo.target_entropy == -1.5
