"""The social agent zoo: registry and errors, user agents (decorator, entry points), batched
act on real observations, keep_lane-v0 driving, the policies.py adapter, and trained
checkpoints frozen with `marl-drive zoo add` (real SUMO, real training runs)."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
import torch

from conftest import EGO
from marl_drive import zoo
from marl_drive.cli import main as cli_main
from marl_drive.envs.config import ACTION_TYPES
from marl_drive.envs.core import EVENTS
from marl_drive.policies import make_policy
from marl_drive.zoo import registry
from marl_drive.zoo.cli import main as zoo_main

BUILTIN = ("random-v0", "keep_lane-v0", "sumo-v0")


@pytest.fixture(autouse=True)
def zoo_folder(tmp_path, monkeypatch):
    """Frozen agents go to a temporary zoo folder; registrations made by a test are undone."""
    folder = tmp_path / "zoo"
    monkeypatch.setenv("MARL_DRIVE_ZOO", str(folder))
    zoo.names()  # the built-ins are registered before the snapshot
    monkeypatch.setattr(registry, "_SPECS", dict(registry._SPECS))
    return folder


def batch_of(obs: dict) -> dict:
    """The PettingZoo view's per-agent observations stacked into one (k, ...) batch."""
    return zoo.stack_observations([obs[a] for a in sorted(obs)])


# ---------------------------------------------------------------------------- registry


def test_names_and_specs_of_the_builtins():
    assert set(BUILTIN) <= set(zoo.names())
    for name in BUILTIN:
        spec = zoo.info(name)
        assert spec.actions == ACTION_TYPES and spec.source == "built-in" and spec.description
    keep = zoo.info("keep_lane-v0")
    assert keep.observations == {
        "lane": (),
        "continuous": ("ego", "waypoints"),
        "actuator_dynamic": ("ego", "waypoints"),
    }
    agent = zoo.make("keep_lane-v0", action="continuous", dt=0.2, wheelbase=2.5)
    assert (agent.name, agent.action, agent.observations) == ("keep_lane-v0", "continuous", ("ego", "waypoints"))
    assert agent.interface.dt == 0.2 and agent.interface.wheelbase == 2.5 and not agent.sumo_driven
    assert zoo.make("sumo-v0", action="lane").sumo_driven


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: zoo.make("keep_lan-v0", action="lane"), "did you mean 'keep_lane-v0'"),
        (lambda: zoo.make("teleport-v3", action="lane"), "unknown zoo agent .teleport-v3.; registered: .*random-v0"),
        (lambda: zoo.make("keep_lane", action="lane"), "no version.*did you mean 'keep_lane-v0'"),
        (lambda: zoo.make("keep_lane-v0"), "give action="),
        (lambda: zoo.make("keep_lane-v0", action="warp"), "'warp' is not an action type"),
        (
            lambda: zoo.make("keep_lane-v0", action="continuous", observations=("ego",)),
            r"reads the observations \['ego', 'waypoints'\]; the env lacks \['waypoints'\]",
        ),
        (lambda: zoo.make("keep_lane-v0", action="lane", wheel_base=3.0), "unknown agent interface.*wheel_base"),
        (lambda: zoo.make("keep_lane-v0", action="lane", dt=0), "dt=0: must be a positive"),
        (lambda: zoo.make("no.such.module:x-v0", action="lane"), "cannot import 'no.such.module'"),
    ],
)
def test_make_errors(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_an_agent_that_cannot_emit_the_env_action_type(make):
    @zoo.register("lane_only-v0", actions="lane", description="lane actions only")
    class LaneOnly(zoo.ZooAgent):
        def act(self, obs):
            return np.zeros(zoo.batch_size(obs), np.int64)

    env = make("loop", action="continuous")
    with pytest.raises(ValueError, match=r"'lane_only-v0' cannot emit 'continuous' actions; it emits \['lane'\]"):
        zoo.make("lane_only-v0", env=env)
    env = make("loop", action="continuous", observations=("ego", "neighbors"))
    with pytest.raises(ValueError, match="env lacks.*waypoints"):
        zoo.make("keep_lane-v0", env=env)
    with pytest.raises(ValueError, match="not a marl_drive environment"):
        zoo.make("keep_lane-v0", env=object())


def test_register_decorator_and_its_errors():
    @zoo.register(
        "creep-v0",
        actions=("continuous", "actuator_dynamic"),
        observations=("ego",),
        description="crawls straight ahead",
    )
    def make_creep(action, interface):
        class Creep:  # any object with act(); the registry sets name, action, observations
            def act(self, obs):
                out = np.zeros((len(obs["ego"]), 3), np.float32)
                out[:, 0] = 0.1
                return out

        return Creep()

    assert "creep-v0" in zoo.names()
    assert zoo.info("creep-v0").source == f"module {__name__}"
    agent = zoo.make("creep-v0", action="actuator_dynamic")
    assert (agent.name, agent.action, agent.actions, agent.observations) == (
        "creep-v0",
        "actuator_dynamic",
        ("continuous", "actuator_dynamic"),
        ("ego",),
    )
    assert agent.sumo_driven is False
    agent.reset(3)  # a default reset is provided
    np.testing.assert_array_equal(agent.act({"ego": np.zeros((4, 12), np.float32)})[:, 0], np.float32(0.1))

    with pytest.raises(ValueError, match="'creep' has no version.*creep-v0"):
        zoo.register("creep", actions="lane")(make_creep)
    with pytest.raises(ValueError, match="unknown action type.*'fly'"):
        zoo.register("fly-v0", actions=("fly",))(make_creep)
    with pytest.raises(ValueError, match="unknown observation kind.*'lidar'"):
        zoo.register("lidar-v0", actions="lane", observations=("ego", "lidar"))(make_creep)
    with pytest.raises(ValueError, match="per action type.*missing"):
        zoo.register("half-v0", actions=("lane", "continuous"), observations={"lane": ()})(make_creep)
    with pytest.raises(ValueError, match="already registered.*'keep_lane-v1'"):
        zoo.register("keep_lane-v0", actions="lane")(make_creep)
    zoo.register("empty-v0", actions="lane")(lambda action, interface: object())
    with pytest.raises(ValueError, match="returned .* no act"):
        zoo.make("empty-v0", action="lane")


def _write_plugin(folder, module: str, entry_points: str) -> None:
    """A module and an installed distribution (dist-info with entry_points.txt) on sys.path."""
    folder.mkdir()
    (folder / f"{module}.py").write_text(
        textwrap.dedent("""
        import numpy as np
        from marl_drive import zoo

        @zoo.register("always_left-v0", actions="lane", observations=("ego",), description="changes left")
        def make_left(action, interface):
            class Left:
                def act(self, obs):
                    return np.full(len(obs["ego"]), 2, np.int64)
            return Left()
        """)
    )
    info = folder / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{zoo.ENTRY_POINT_GROUP}]\n{entry_points}\n")


def test_entry_points_of_installed_packages_are_discovered(tmp_path, monkeypatch, capsys, make):
    module = f"zoo_plugin_{tmp_path.name}"[:60].replace("-", "_")
    _write_plugin(
        tmp_path / "site",
        module,
        f"always_left-v0 = {module}:make_left\nbroken-v0 = {module}:nothing\nnot_versioned = {module}:make_left",
    )
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.delitem(sys.modules, module, raising=False)
    with pytest.warns(UserWarning, match="not_versioned"):
        found = zoo.names()
    assert {"always_left-v0", "broken-v0"} <= set(found) and module not in sys.modules  # listed, not imported

    env = make("loop", n_agents=2, seed=0)
    obs, _ = env.reset(seed=0)
    agent = zoo.make("always_left-v0", env=env)
    assert agent.name == "always_left-v0" and agent.observations == ("ego",)
    np.testing.assert_array_equal(agent.act(batch_of(obs)), [2, 2])
    assert zoo.info("always_left-v0").source == f"entry point {module}:make_left"
    with pytest.raises(ValueError, match="broken-v0.*entry point.*failed"):
        zoo.make("broken-v0", action="lane")
    with pytest.warns(UserWarning):
        assert zoo_main(["list"]) == 0
    out = capsys.readouterr().out
    assert "always_left-v0" in out and "changes left" in out and "broken-v0" in out and "cannot load" in out
    monkeypatch.delitem(sys.modules, module, raising=False)


def test_module_prefixed_names_import_the_module(tmp_path, monkeypatch):
    _write_plugin(tmp_path / "site", "zoo_prefixed_plugin", "")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.delitem(sys.modules, "zoo_prefixed_plugin", raising=False)
    agent = zoo.make("zoo_prefixed_plugin:always_left-v0", action="lane")
    assert agent.name == "always_left-v0"
    monkeypatch.delitem(sys.modules, "zoo_prefixed_plugin", raising=False)


# ------------------------------------------------------------------ batched act, real envs


@pytest.mark.parametrize("action", ACTION_TYPES)
def test_batched_act_on_real_observations(make, action):
    env = make("loop", n_agents=3, seed=0, action=action)
    obs, _ = env.reset(seed=0)
    space = env.core.action_space
    agents = {name: zoo.make(name, env=env) for name in BUILTIN}
    for step in range(4):
        batch = batch_of(obs)
        for name, agent in agents.items():
            agent.reset(step)
            out = agent.act(batch)
            if action == "lane":
                assert out.shape == (3,) and out.dtype.kind == "i", (name, out)
            else:
                assert out.shape == (3, 3) and out.dtype == np.float32, (name, out)
            assert all(space.contains(a if action != "lane" else int(a)) for a in out), (name, out)
            one = agent.act(
                {k: v[1:2] if not isinstance(v, dict) else {s: w[1:2] for s, w in v.items()} for k, v in batch.items()}
            )
            assert one.shape == (1,) + out.shape[1:]
            if name != "random-v0":  # deterministic: a batch of one gives that vehicle's action
                np.testing.assert_array_equal(one[0], out[1])
        acts = agents[("random-v0", "keep_lane-v0", "sumo-v0")[step % 3]].act(batch)
        obs, *_ = env.step(dict(zip(sorted(obs), acts.tolist() if action == "lane" else acts, strict=True)))
    assert agents["sumo-v0"].sumo_driven and not agents["keep_lane-v0"].sumo_driven
    if action == "lane":
        np.testing.assert_array_equal(agents["keep_lane-v0"].act(batch_of(obs)), 0)
    # the random agent is seeded by reset(seed)
    first = agents["random-v0"]
    first.reset(7)
    a = first.act(batch_of(obs))
    first.reset(7)
    np.testing.assert_array_equal(a, first.act(batch_of(obs)))


@pytest.mark.parametrize("action", ["continuous", "actuator_dynamic"])
def test_keep_lane_drives_around_the_loop_without_leaving_the_road(make, action):
    env = make("loop", n_agents=2, seed=0, action=action, episode_steps=400)
    agent = zoo.make("keep_lane-v0", env=env)
    obs, infos = env.reset(seed=0)
    start = {a: infos[a]["route_progress"] for a in obs}
    for step in range(300):
        obs, rewards, terms, truncs, infos = env.step(dict(zip(sorted(obs), agent.act(batch_of(obs)), strict=True)))
        assert sorted(env.agents) == sorted(env.possible_agents), (step, infos)
        for a in obs:
            assert abs(obs[a]["ego"][EGO["lateral_offset"]]) < 1.0, (step, a, obs[a]["ego"])
    for a in env.possible_agents:
        assert not any(infos[a]["events"][e] for e in EVENTS), infos[a]["events"]
        assert infos[a]["route_progress"] - start[a] > 200.0  # about 80 % of the speed limit for 30 s


@pytest.mark.parametrize("action", ["continuous", "actuator_dynamic"])
def test_keep_lane_follows_its_lane_through_every_turn_of_the_built_ins(make, action):
    """Without traffic, keep_lane-v0 takes every movement of the crossing (right turns, the
    tightest, included) and the roundabout and merge missions to their goals, on the road."""
    from marl_drive.scenarios.builtin import ARMS, _exit_of

    runs = [
        (
            "intersection_unsignalised",
            {
                "missions": [
                    {
                        "route": [f"{arm}_in", f"{_exit_of(arm, move)}_out"],
                        "start_lane": 0,
                        "start_pos": 50.0,
                        "goal_pos": 40.0,
                    }
                ]
            },
        )
        for arm in ARMS
        for move in ("right", "left", "straight")
    ]
    runs += [("roundabout", {"n_agents": 4}), ("merge", {"n_agents": 2})]
    for scenario, settings in runs:
        env = make(scenario, seed=0, action=action, density=0.0, flow_rate=0.0, **settings)
        agent = zoo.make("keep_lane-v0", env=env)
        obs, _ = env.reset(seed=0)
        ended = {}
        while env.agents:
            obs, _, terms, truncs, infos = env.step(dict(zip(sorted(obs), agent.act(batch_of(obs)), strict=False)))
            ended.update({a: {e for e, on in infos[a]["events"].items() if on} for a in infos if terms[a] or truncs[a]})
        assert ended and all(e == {"reached_goal"} for e in ended.values()), (scenario, settings, ended)


# ---------------------------------------------------------------------- policies.py adapter


@pytest.mark.parametrize("action", ACTION_TYPES)
def test_make_policy_is_the_zoo_agent_on_the_stacked_batch(make, action):
    env = make("loop", n_agents=3, seed=0, action=action)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        for name, zoo_name in (("keep_lane", "keep_lane-v0"), ("random", "random-v0")):
            policy = make_policy(name, env, seed=5)
            agent = zoo.make(zoo_name, env=env)
            agent.reset(5)
            live = sorted(obs)[1:]  # any subset of the live agents, in dict order
            got = policy({a: obs[a] for a in live})
            expected = agent.act(zoo.stack_observations([obs[a] for a in live]))
            assert list(got) == live
            for a, e in zip(live, expected, strict=True):
                if action == "lane":
                    assert type(got[a]) is int and got[a] == e
                else:
                    np.testing.assert_array_equal(got[a], e)
        obs, *_ = env.step(make_policy("keep_lane", env)(obs))
    assert make_policy("random", env)({}) == {}
    assert make_policy("sumo-v0", env).agent.sumo_driven  # any zoo name works too
    with pytest.raises(ValueError, match="unknown policy 'randomly'.*keep_lane"):
        make_policy("randomly", env)
    if action != "lane":
        env = make("loop", action=action, observations=("ego",))
        with pytest.raises(ValueError, match="policy 'keep_lane'.*lacks.*waypoints"):
            make_policy("keep_lane", env)


# --------------------------------------------------------------------- trained, frozen agents

TRAIN = [
    "scenario=merge",
    "scenario.params.episode_steps=100",
    "model=small",
    "logger=csv",
    "logger.progress_bar=false",
    "collector.frames_per_batch=16",
    "collector.total_frames=16",
    "checkpoint_every=1",
    "env.n_agents=2",
]
ALGO = {
    "ppo": ["algo=ppo", "algo.minibatch_size=8", "algo.epochs=1"],
    "sac": [
        "algo=sac",
        "env.action=continuous",
        "algo.warmup_frames=0",
        "algo.buffer_size=32",
        "algo.batch_size=8",
        "algo.updates_per_batch=1",
    ],
    "sac_box": [  # an actor with a box of its own: brakes drawn below 0 are no brake
        "algo=sac",
        "env.action=continuous",
        "model.action_low=[0,-1,-1]",
        "algo.warmup_frames=0",
        "algo.buffer_size=32",
        "algo.batch_size=8",
        "algo.updates_per_batch=1",
    ],
    "dqn": [
        "algo=dqn",
        "model.share_params=false",
        "algo.warmup_frames=0",
        "algo.buffer_size=32",
        "algo.batch_size=8",
        "algo.updates_per_batch=1",
    ],
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """run folders of tiny real training runs: ppo (lane, shared), sac (continuous), dqn (per ego)."""
    from marl_drive.train import compose, train_from_config

    runs = {}

    def get(algo):
        if algo not in runs:
            folder = tmp_path_factory.mktemp(f"run_{algo}")
            runs[algo] = train_from_config(compose([*ALGO[algo], *TRAIN, f"run_dir={folder}"]))["run_dir"]
        return runs[algo]

    return get


def _leaf(obs: dict, key) -> np.ndarray:
    for part in key:
        obs = obs[part]
    return obs


@pytest.mark.parametrize("algo, agent", [("ppo", None), ("sac", None), ("sac_box", None), ("dqn", "ego_1")])
def test_zoo_add_freezes_the_policy_of_a_checkpoint(trained, zoo_folder, capsys, algo, agent):
    from omegaconf import OmegaConf
    from tensordict.nn import set_interaction_type
    from torchrl.envs.utils import ExplorationType, step_mdp

    from marl_drive.train import common

    run = trained(algo)
    name = f"{algo}_merge-v0"
    assert zoo_main(["add", run, name, *(["--agent", agent] if agent else [])]) == 0
    assert f"written: {zoo_folder / name}.pt" in capsys.readouterr().out
    assert name in zoo.names() and zoo.info(name).source == f"file {zoo_folder / name}.pt"

    state = common.load_checkpoint(run)
    env = common.spec_env(OmegaConf.create(state["config"]))
    try:
        policy = common.eval_policy(state, env)
        frozen = zoo.make(name, env=env)  # reads its interface from the TorchRL view too
        assert frozen.action == state["config"]["env"]["action"]
        assert frozen.observations == ("ego", "neighbors", "waypoints", "events")  # the training default
        slots = slice(None) if agent is None else slice(1, 2)  # a per-ego network: its own ego
        td = env.reset()
        with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
            for _ in range(5):
                td = policy(td)
                obs = td.get(("agents", "observation")).numpy()
                np.testing.assert_allclose(
                    frozen.act(obs)[slots], td.get(("agents", "action")).numpy()[slots], rtol=1e-6, atol=1e-7
                )
                # and the network outputs themselves (an untrained argmax says little)
                raw = frozen.net(*(torch.from_numpy(_leaf(obs, i["key"])) for i in frozen.payload["inputs"]))
                scores = {"ppo": "logits", "sac": "params", "sac_box": "params", "dqn": "action_value"}[algo]
                torch.testing.assert_close(raw[slots], td.get(("agents", scores))[slots])
                td = step_mdp(env.step(td))
    finally:
        env.close()


def test_zoo_add_errors_and_a_frozen_agent_in_marl_drive_run(trained, zoo_folder, tmp_path, capsys):
    run = trained("ppo")
    assert zoo_main(["add", str(tmp_path / "nothing"), "x-v0"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert zoo_main(["add", run, "unversioned"]) == 2
    assert "no version" in capsys.readouterr().err
    assert zoo_main(["add", run, "keep_lane-v0"]) == 2
    assert "taken (built-in)" in capsys.readouterr().err
    assert zoo_main(["add", trained("dqn"), "dqn-v0"]) == 2
    err = capsys.readouterr().err
    assert "one network per ego" in err and "--agent" in err and "ego_1" in err
    assert zoo_main(["add", run, "ppo-v0"]) == 0
    assert zoo_main(["add", run, "ppo-v0"]) == 2
    assert "--force" in capsys.readouterr().err
    assert zoo_main(["add", run, "ppo-v0", "--force", "--description", "tiny ppo"]) == 0
    capsys.readouterr()
    with pytest.raises(ValueError, match="cannot emit 'continuous'"):
        zoo.make("ppo-v0", action="continuous")
    assert cli_main(["zoo", "list"]) == 0
    out = capsys.readouterr().out
    assert "ppo-v0" in out and "tiny ppo" in out and "keep_lane-v0" in out and "lane, continuous" in out
    # a frozen agent drives `marl-drive run` like the baselines
    assert cli_main(["run", "merge", "--agents", "2", "--policy", "ppo-v0"]) == 0
    assert "ego_1" in capsys.readouterr().out


def test_a_frozen_agent_drives_bubble_vehicles_with_its_own_actions(trained, zoo_folder, make):
    """Vehicles a bubble takes over get exactly the training policy's actions on their
    observations (the checkpoint's deterministic policy, as `marl-drive eval` builds it), in
    one call per step."""
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from tensordict.nn import set_interaction_type
    from torchrl.envs.utils import ExplorationType

    from marl_drive.train import common

    state = common.load_checkpoint(trained("ppo"))
    spec_env = common.spec_env(OmegaConf.create(state["config"]))  # never reset: no SUMO of its own
    source = common.eval_policy(state, spec_env)
    n = spec_env.n_agents

    def source_actions(obs: dict) -> np.ndarray:
        """The training policy's action for each vehicle's observation, put in every ego slot."""

        def slots(x, i):
            return (
                {k: slots(v, i) for k, v in x.items()}
                if isinstance(x, dict)
                else torch.from_numpy(np.repeat(np.asarray(x)[i : i + 1], n, axis=0))
            )

        out = []
        for i in range(zoo.batch_size(obs)):
            td = spec_env.fake_tensordict().exclude("next")
            td.set(("agents", "observation"), TensorDict(slots(obs, i), batch_size=[n]))
            with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
                out.append(int(source(td).get(("agents", "action"))[0]))
        return np.array(out)

    assert zoo_main(["add", trained("ppo"), "ppo_bubble-v0"]) == 0
    bubble = {"zone": {"circle": [100.0, -3.0, 30.0]}, "airlock": 10.0, "agent": "ppo_bubble-v0", "capacity": 6}
    env = make("merge", seed=0, bubbles=[bubble])
    fleet = env.core.social
    agent = fleet.agents[0]
    calls = []
    act = agent.act
    agent.act = lambda obs: calls.append((obs, act(obs))) or calls[-1][1]
    env.reset(seed=0)
    checked = 0
    for _ in range(150):
        env.step({a: 0 for a in env.agents})
        if not env.agents:
            env.reset()
        driven = np.flatnonzero(fleet.state == 2)
        if not calls or not driven.size:
            continue
        obs, out = calls[-1]
        assert set(obs) == {"ego", "neighbors", "waypoints", "events"}
        np.testing.assert_array_equal(source_actions(obs), out)
        # the batch was every vehicle the bubble holds; the driven ones get these actions next
        slots = fleet.agent_slots[0]
        held = slots[(fleet.state[slots] != 0) & (fleet.ego.row[slots] >= 0)]
        assert set(driven) <= set(held) and len(out) == held.size
        np.testing.assert_array_equal(fleet.pending[held], out)
        checked += 1
    assert checked > 10 and env.social_stats()["captured"] >= 1
    spec_env.close()


def test_social_agents_observe_junction_foes_and_an_untimed_clock(make):
    """Social vehicles get the kinds their zoo agent asks for, read for them alone: the
    junction foes of each vehicle, and `time_left` 1 (they have no time limit)."""
    seen = []

    @zoo.register("foe_watcher-v0", actions="lane", observations=("ego", "junction_foes", "time_left"))
    def make_watcher(action, interface):
        class Watcher:
            def act(self, obs):
                seen.append(obs)
                return np.zeros(len(obs["ego"]), np.int64)  # keep lane

        return Watcher()

    env = make(
        "intersection_unsignalised",
        n_agents=1,
        seed=0,
        episode_steps=150,
        social_agents=[{"agent": "foe_watcher-v0", "count": 3}],
    )
    env.reset(seed=0)
    while env.agents:
        env.step({a: 0 for a in env.agents})
    assert seen
    for obs in seen:
        assert set(obs) == {"ego", "junction_foes", "time_left"}
        k = len(obs["ego"])
        assert obs["junction_foes"]["features"].shape == (k, 4, 7) and obs["junction_foes"]["mask"].shape == (k, 4)
        assert (obs["time_left"] == 1).all()
        rows = obs["junction_foes"]["features"][obs["junction_foes"]["mask"] == 1]
        assert np.isfinite(rows).all()
        assert (rows[:, 2] >= rows[:, 0]).all() and (rows[:, 3] >= rows[:, 1]).all()  # the exit lies beyond the entry
    assert any(obs["junction_foes"]["mask"].any() for obs in seen)  # they meet crossing traffic
