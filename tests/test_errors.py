"""Bad input and failures: each raises early with a message that names the problem, and
the environment (or the next one) still works afterwards.
"""

from __future__ import annotations

import libsumo
import numpy as np
import pytest

import marl_drive
from conftest import BUILTINS, CHANGE_LEFT, KEEP_LANE, SLOW_DOWN, events_of, run_episode
from marl_drive.scenarios import ScenarioError


def assert_words(exc: BaseException, *words: str) -> None:
    for word in words:
        assert word in str(exc), f"{word!r} not in: {exc}"


# ------------------------------------------------------------------------------- actions

BAD_ACTIONS = [
    4,
    -1,
    17,
    2**70,  # beyond int64
    "a",
    [1, 2],
    np.array([0, 1]),
    1.5,
    float("nan"),
    float("inf"),
    True,
    np.bool_(False),
    None,
    {"x": 1},
]


@pytest.fixture
def loop3(make):
    env = make("loop", n_agents=3, seed=0)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("bad", BAD_ACTIONS, ids=repr)
def test_action_outside_the_space_names_the_agent_and_the_space(loop3, bad):
    env = loop3
    env.step({a: KEEP_LANE for a in env.agents})
    steps, time = env.core.steps, libsumo.simulation.getTime()
    actions = {"ego_0": KEEP_LANE, "ego_1": bad, "ego_2": KEEP_LANE}
    with pytest.raises(ValueError) as err:
        env.step(actions)
    assert_words(err.value, "ego_1", "Discrete(4)")
    assert "ego_0" not in str(err.value)
    # the rejected step did not happen; the env goes on
    assert env.core.steps == steps and libsumo.simulation.getTime() == time
    obs, rewards, terms, truncs, infos = env.step({a: KEEP_LANE for a in env.agents})
    assert set(obs) == set(env.possible_agents)


@pytest.mark.parametrize("bad", [4, -1, "a", 1.5, float("nan"), True], ids=repr)
def test_gymnasium_view_rejects_bad_actions(make, bad):
    env = make.gym("loop", seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError) as err:
        env.unwrapped.step(bad)
    assert_words(err.value, "ego_0", "Discrete(4)")
    env.unwrapped.step(KEEP_LANE)


@pytest.mark.parametrize("good", [0, 3, np.int64(2), np.int8(1), np.array(1)], ids=repr)
def test_integer_actions_of_any_integer_type_are_accepted(loop3, good):
    loop3.step({a: good for a in loop3.agents})


def test_missing_action_for_a_live_agent(loop3):
    with pytest.raises(ValueError) as err:
        loop3.step({"ego_0": KEEP_LANE, "ego_2": KEEP_LANE})
    assert_words(err.value, "no action", "ego_1")
    with pytest.raises(ValueError, match="ego_0"):
        loop3.step({})


def test_step_before_reset(make):
    env = make("loop", n_agents=1, seed=0)
    with pytest.raises(RuntimeError) as err:
        env.step({"ego_0": KEEP_LANE})
    assert_words(err.value, "reset")
    env.reset()
    env.step({"ego_0": KEEP_LANE})


def test_step_after_the_episode_ended(make):
    env = make("loop", n_agents=2, seed=0, episode_steps=3)
    run_episode(env, KEEP_LANE)
    assert env.agents == []
    with pytest.raises(RuntimeError) as err:
        env.step({})
    assert_words(err.value, "done", "reset")


# ------------------------------------------------------------------ scenarios and settings


def test_unknown_scenario_lists_the_builtins_before_sumo_starts():
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env("looop")
    assert_words(err.value, "unknown scenario", "'looop'", ".net.xml", *BUILTINS)
    assert not libsumo.simulation.isLoaded()


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env(tmp_path / "nowhere" / "city.net.xml")
    assert_words(err.value, "does not exist", "city.net.xml")
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env(str(tmp_path / "city.sumocfg"))
    assert_words(err.value, "does not exist", "city.sumocfg")


def test_wrong_file_extension(tmp_path):
    (tmp_path / "map.osm").write_text("<osm/>")
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env(tmp_path / "map.osm")
    assert_words(err.value, "extension", ".net.xml", ".sumocfg")


def test_invalid_network_file(tmp_path):
    bad = tmp_path / "garbage.net.xml"
    bad.write_text("this is <<< not a SUMO network")
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env(bad)
    assert_words(err.value, "cannot read", "garbage.net.xml")
    assert not libsumo.simulation.isLoaded()


def test_sumocfg_without_a_network(tmp_path):
    cfg = tmp_path / "empty.sumocfg"
    cfg.write_text("<configuration><input/></configuration>")
    with pytest.raises(ScenarioError) as err:
        marl_drive.make_env(cfg)
    assert_words(err.value, "net-file", "empty.sumocfg")


def test_unknown_override_names_it_and_the_valid_ones():
    with pytest.raises(ValueError) as err:
        marl_drive.make_env("loop", lanse=2)
    assert_words(err.value, "'lanse'", "lanes", "radius", "density", "safety", "neighbors")
    with pytest.raises(ValueError) as err:
        marl_drive.make_env("merge", radius=50.0)  # a loop parameter, not one of the merge's
    assert_words(err.value, "'radius'", "ramp_length")


def test_bad_scenario_parameter_value():
    with pytest.raises(ValueError) as err:
        marl_drive.make_env("loop", lanes="3")
    assert_words(err.value, "'lanes'", "int")


@pytest.mark.parametrize(
    "kwargs,words",
    [
        (dict(observations=("ego", "lidar")), ["'lidar'", "ego", "neighbors", "waypoints"]),
        (dict(observations="lidar"), ["'lidar'", "ego"]),
        (dict(observations=()), ["observations", "ego"]),
        (dict(action="steer"), ["'steer'", "lane"]),
        (dict(safety="maybe"), ["'maybe'", "on", "off", "relaxed"]),
        (dict(safety=True), ["safety", "relaxed"]),
        (dict(n_agents=0), ["n_agents", "0", "1 to 32"]),
        (dict(n_agents=33), ["n_agents", "33", "1 to 32"]),
        (dict(n_agents=2.0), ["n_agents", "2.0"]),
        (dict(n_agents=True), ["n_agents", "True"]),
        (dict(neighbors=0), ["neighbors", "at least 1"]),
        (dict(waypoints=0), ["waypoints", "at least 1"]),
        (dict(neighbor_radius=-1.0), ["neighbor_radius", "positive"]),
        (dict(done_on={"crash": True}), ["'crash'", "collision"]),
        (dict(reward_weights={"speed": 1.0}), ["'speed'", "progress"]),
        (dict(reward_terms={"progress": lambda s: 0.0}), ["'progress'", "built-in"]),
        (dict(reward_terms={"bonus": 3.0}), ["'bonus'", "callable"]),
    ],
    ids=lambda v: str(v) if not isinstance(v, dict) else ",".join(v),
)
def test_bad_environment_settings(kwargs, words):
    with pytest.raises(ValueError) as err:
        marl_drive.make_env("loop", **kwargs)
    assert_words(err.value, *words)
    assert not libsumo.simulation.isLoaded()


NAN = float("nan")


# issue 13: inputs that passed silently or failed badly; each must name the field, the value
# and what is allowed, before SUMO starts
@pytest.mark.parametrize(
    "kwargs,words",
    [
        (dict(reward_weights={"goal": NAN}), ["reward_weights['goal']", "nan", "finite number"]),
        (dict(reward_weights={"progress": "1"}), ["reward_weights['progress']", "'1'", "finite number"]),
        (dict(reward_weights={"goal": float("inf")}), ["reward_weights['goal']", "inf", "finite number"]),
        (dict(reward_weights={"goal": True}), ["reward_weights['goal']", "True", "finite number"]),
        (dict(reward_weights="goal"), ["reward_weights='goal'", "dict", "progress"]),
        (dict(not_moving_seconds=-1, done_on={"not_moving": True}), ["not_moving_seconds=-1", "positive number"]),
        (dict(not_moving_seconds="60"), ["not_moving_seconds='60'", "positive number"]),
        (dict(not_moving_distance=0.0), ["not_moving_distance=0.0", "positive number"]),
        (dict(not_moving_distance=NAN), ["not_moving_distance=nan", "positive number"]),
        (dict(sumo_args="--begin 5"), ["sumo_args='--begin 5'", "list of strings", "['--begin', '5']"]),
        (dict(sumo_args=["--begin", 5]), ["sumo_args=['--begin', 5]", "strings", "['--begin', '5']"]),
        (dict(sumo_args=None), ["sumo_args=None", "list or tuple of strings"]),
        (dict(time_to_teleport="soon"), ["time_to_teleport='soon'", "number of seconds"]),
        (dict(time_to_teleport=NAN), ["time_to_teleport=nan", "finite number"]),
        (dict(speed_mode=-7), ["speed_mode=-7", "0 to 127"]),
        (dict(speed_mode=128), ["speed_mode=128", "0 to 127"]),
        (dict(speed_mode=31.0), ["speed_mode=31.0", "integer"]),
        (dict(speed_mode=True), ["speed_mode=True", "integer"]),
        (dict(lane_change_mode=4096), ["lane_change_mode=4096", "0 to 4095"]),
        (dict(lane_change_mode=-1), ["lane_change_mode=-1", "0 to 4095"]),
        (dict(done_on="collision"), ["done_on='collision'", "dict", "True/False", "off_road"]),
        (dict(done_on={"collision": "yes"}), ["done_on['collision']='yes'", "True or False"]),
        (dict(done_on={"not_moving": 1}), ["done_on['not_moving']=1", "True or False"]),
        (dict(seed=1.5), ["seed=1.5", "int or None"]),
        (dict(seed=True), ["seed=True", "int or None"]),
        (dict(seed="1"), ["seed='1'", "int or None"]),
        (dict(n_agents=np.float64(2.0)), ["n_agents=", "2.0", "integer"]),
        (dict(num_envs=True), ["num_envs=True", "integer"]),
        (dict(neighbors=True), ["neighbors=True", "at least 1"]),
        (dict(waypoints=np.float64(3.0)), ["waypoints=", "3.0", "integer"]),
        (dict(occupancy_size=2.0), ["occupancy_size=2.0", "integer"]),
        (dict(rgb_size=False), ["rgb_size=False", "integer"]),
        (dict(neighbor_radius=NAN), ["neighbor_radius=nan", "positive number"]),
        (dict(neighbor_radius="50"), ["neighbor_radius='50'", "positive number"]),
        (dict(lane_change_duration=-1.0), ["lane_change_duration=-1.0", "at least 0"]),
        (dict(wheelbase="3"), ["wheelbase='3'", "positive"]),
        (dict(safety=["on"]), ["safety=['on']", "relaxed"]),
        (dict(density=NAN), ["'density'", "nan", "finite number"]),
        (dict(flow_rate=float("inf")), ["'flow_rate'", "inf", "finite number"]),
        (dict(vehicle_types={"car": {"probability": NAN}}), ["'probability'", "nan", "finite number"]),
        (dict(vehicle_types={"car": {"probability": -1.0}}), ["'probability'", "-1.0", "> 0"]),
    ],
    ids=lambda v: repr(v) if not isinstance(v, dict) else repr(v)[:60],
)
def test_bad_values_name_the_field_the_value_and_what_is_allowed(kwargs, words):
    with pytest.raises(ValueError) as err:  # ScenarioError (a ValueError) for scenario parameters
        marl_drive.make_env("loop", **kwargs)
    assert_words(err.value, *words)
    assert "['c', 'o'" not in str(err.value) and "'-', '-'" not in str(err.value)  # no string split up
    assert not libsumo.simulation.isLoaded()


@pytest.mark.parametrize("integer", [np.int64, np.int32, np.uint16, int])
def test_integers_of_any_type_are_accepted_and_made_ints(integer):
    config = marl_drive.EnvConfig(
        n_agents=integer(2),
        num_envs=integer(3),
        seed=integer(7),
        neighbors=integer(4),
        waypoints=integer(5),
        occupancy_size=integer(16),
        rgb_size=integer(8),
        speed_mode=integer(31),
        lane_change_mode=integer(513),
        reward_weights={"goal": integer(5)},
        not_moving_seconds=integer(10),
    )
    for name in (
        "n_agents",
        "num_envs",
        "seed",
        "neighbors",
        "waypoints",
        "occupancy_size",
        "rgb_size",
        "speed_mode",
        "lane_change_mode",
    ):
        assert type(getattr(config, name)) is int and getattr(config, name) > 0, name
    assert type(config.reward_weights["goal"]) is float and config.reward_weights["goal"] == 5.0
    assert config.sumo_modes == (31, 513)
    built = marl_drive.scenarios.build("loop", integer(2), seed=integer(3), lanes=integer(2))
    assert len(built.missions) == 2


def test_numpy_integer_settings_work_through_make_env(make):
    env = make(
        "loop",
        n_agents=np.int64(2),
        num_envs=np.int64(1),
        seed=np.int64(0),
        neighbors=np.int32(4),
        sumo_args=["--begin", "0"],
        reward_weights={"goal": np.float32(10.0)},
    )
    assert env.core.config.n_agents == 2 and type(env.core.config.n_agents) is int
    assert env.possible_agents == ["ego_0", "ego_1"]
    assert env.core.config.sumo_args == ("--begin", "0")
    with pytest.raises(ValueError) as err:
        env.reset(seed=1.5)
    assert_words(err.value, "seed=1.5", "int or None")
    with pytest.raises(ValueError) as err:
        env.reset(seed=True)
    assert_words(err.value, "seed=True", "int or None")
    assert not libsumo.simulation.isLoaded()  # rejected before SUMO starts
    obs, infos = env.reset(seed=np.int64(3))
    assert env.core.episode_seed == 3 and set(obs) == {"ego_0", "ego_1"}
    env.step({a: KEEP_LANE for a in env.agents})


def test_gymnasium_view_is_for_one_ego(make):
    import gymnasium

    with pytest.raises(ValueError) as err:
        gymnasium.make("marl_drive/Driving-v0", scenario="loop", n_agents=2)
    assert_words(err.value, "one ego", "make_env")


def test_bad_reward_term_output(make):
    env = make("loop", n_agents=2, seed=0, reward_terms={"bad": lambda step: np.ones(5)})
    env.reset()
    with pytest.raises(ValueError) as err:
        env.step({a: KEEP_LANE for a in env.agents})
    assert_words(err.value, "'bad'", "(5,)", "(2,)")
    env = make("loop", n_agents=1, seed=0, reward_terms={"inf": lambda step: np.inf})
    env.reset()
    with pytest.raises(ValueError) as err:
        env.step({"ego_0": KEEP_LANE})
    assert_words(err.value, "'inf'", "finite")


# --------------------------------------------------------------- one simulation per process


def test_second_env_in_the_same_process(make):
    first = make("loop", n_agents=1, seed=0)
    first.reset()
    second = None
    with pytest.raises(RuntimeError) as err:
        second = marl_drive.make_env("merge", n_agents=1, seed=0)  # may raise here ...
        second.reset()  # ... or, at the latest, when it would start SUMO
    if second is not None:
        second.close()
    assert_words(err.value, "one per process", "close")
    # the first env is unharmed and, once it is closed, another can run
    first.step({"ego_0": KEEP_LANE})
    assert first.core.sim.running
    env = make("merge", n_agents=1, seed=0)
    env.reset()
    env.step({"ego_0": KEEP_LANE})


def test_close_is_idempotent_and_frees_the_process(make):
    env = make("loop", n_agents=1, seed=0)
    env.reset()
    env.close()
    env.close()
    assert not libsumo.simulation.isLoaded()
    env = make("loop", n_agents=1, seed=0)
    env.reset()


# --------------------------------------------------------------------------- SUMO failures


def test_ego_removed_behind_the_envs_back_is_lost(make):
    env = make("loop", n_agents=3, seed=0, episode_steps=50)
    env.reset(seed=0)
    for _ in range(5):
        env.step({a: KEEP_LANE for a in env.agents})
    libsumo.vehicle.remove("ego_0")
    obs, rewards, terms, truncs, infos = env.step({a: KEEP_LANE for a in env.agents})
    assert truncs["ego_0"] and not terms["ego_0"]
    assert events_of(infos["ego_0"]) == {"lost"}
    assert rewards["ego_0"] == 0.0  # gone from SUMO: no progress read, and "lost" carries no reward weight
    assert env.agents == ["ego_1", "ego_2"]
    assert not any(terms[a] or truncs[a] for a in ("ego_1", "ego_2"))
    steps = 6
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: KEEP_LANE for a in env.agents})
        steps += 1
        assert "ego_0" not in obs
    assert steps == 50
    assert all(events_of(infos[a]) == {"reached_max_steps"} for a in ("ego_1", "ego_2"))


@pytest.mark.parametrize(
    "action_type,action",
    [
        ("lane", KEEP_LANE),
        ("lane", SLOW_DOWN),
        ("lane", CHANGE_LEFT),
        ("continuous", np.array([0.5, 0.0, 0.0], np.float32)),
    ],
    ids=["keep_lane", "slow_down", "change_lane_left", "continuous"],
)
def test_sumo_closed_behind_the_envs_back_then_reset_recovers(make, action_type, action):
    env = make("loop", n_agents=2, seed=0, action=action_type)
    env.reset(seed=0)
    warm_up = KEEP_LANE if action_type == "lane" else action  # so that `action` is a new command
    for _ in range(5):
        env.step({a: warm_up for a in env.agents})
    libsumo.close()  # an unrecoverable failure
    with pytest.raises(marl_drive.SimulationError) as err:  # the library's error for it
        env.step({a: action for a in env.agents})
    assert_words(err.value, "SUMO")
    obs, infos = env.reset(seed=0)
    assert env.agents == env.possible_agents
    obs, rewards, *_ = env.step({a: action for a in env.agents})
    assert set(rewards) == set(env.possible_agents)
    # and the recovered env still behaves like a fresh one
    first = run_episode(env, action, seed=1, max_steps=30, record=True)
    env = make("loop", n_agents=2, seed=0, action=action_type)
    fresh = run_episode(env, action, seed=1, max_steps=30, record=True)
    assert [t[2] for t in first.trace] == [t[2] for t in fresh.trace]
