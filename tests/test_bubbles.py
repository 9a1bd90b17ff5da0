"""Bubbles and social vehicles (real SUMO through libsumo): background vehicles observed in
the airlock, driven by a zoo agent inside, handed back to SUMO on their own route outside;
capacity and vType limits; bubbles that follow an ego; vehicles social agents drive from
the start; the egos' API untouched; clear errors for bad settings; a short PPO run against
social agents."""

from __future__ import annotations

from pathlib import Path

import libsumo
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from conftest import SLOW_DOWN, assert_obs_equal
from marl_drive import zoo
from marl_drive.envs import EnvConfig, make_core
from marl_drive.envs.config import SAFETY_MODES
from marl_drive.policies import make_policy
from marl_drive.zoo import registry

CENTRE, RADIUS, AIRLOCK = (100.0, 0.0), 30.0, 15.0  # on the loop's ring (radius 100 around the origin)
BUBBLE = {"zone": {"circle": [*CENTRE, RADIUS]}, "airlock": AIRLOCK, "agent": "keep_lane-v0", "capacity": 10}
SUMO_MODES = (31, 1621)  # what the background vehicles of the built-in scenarios drive with


@pytest.fixture(autouse=True)
def own_registrations(monkeypatch):
    """Agents registered by a test are forgotten after it."""
    zoo.names()
    monkeypatch.setattr(registry, "_SPECS", dict(registry._SPECS))


@pytest.fixture
def braking_agent():
    """A zoo agent that always slows down: vehicles it drives crawl, so its control shows."""

    @zoo.register("always_brake-v0", actions="lane", description="slow_down, always")
    class AlwaysBrake(zoo.ZooAgent):
        calls = []

        def act(self, obs):
            k = zoo.batch_size(obs)
            AlwaysBrake.calls.append(k)
            return np.full(k, SLOW_DOWN, np.int64)

    return AlwaysBrake


def distance(vid: str) -> float:
    """Distance of a vehicle's box centre from the bubble centre (SUMO reports the front)."""
    x, y = libsumo.vehicle.getPosition(vid)
    angle = np.radians(90.0 - libsumo.vehicle.getAngle(vid))
    half = 0.5 * libsumo.vehicle.getLength(vid)
    return float(np.hypot(x - half * np.cos(angle) - CENTRE[0], y - half * np.sin(angle) - CENTRE[1]))


def keep_lane(env):
    return make_policy("keep_lane", env)


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_a_vehicle_is_observed_driven_and_handed_back_on_its_route(make, action):
    env = make("loop", seed=0, action=action, bubbles=[BUBBLE])
    policy = keep_lane(env)
    obs, _ = env.reset(seed=0)
    own = (0, 0) if action == "continuous" else SAFETY_MODES["on"]
    trace, route = [], None
    target = None
    for _ in range(600):
        obs, *_ = env.step(policy(obs))
        held = env.social_stats()["vehicles"]
        if target is None:
            target = next((v for v, s in held.items() if s == "observed"), None)
            if target is None:
                continue
            route = tuple(libsumo.vehicle.getRoute(target))
        state = held.get(target, "sumo")
        trace.append(
            (
                state,
                distance(target),
                libsumo.vehicle.getSpeedMode(target),
                libsumo.vehicle.getLaneChangeMode(target),
                libsumo.vehicle.getRouteIndex(target),
            )
        )
        if (
            state == "sumo"
            and any(t[0] == "driven" for t in trace)
            and len(trace) > 40 + trace.index(next(t for t in trace if t[0] == "sumo"))
        ):
            break
    assert target is not None, "no vehicle reached the airlock"
    states = [t[0] for t in trace]
    # observed (in the airlock, SUMO still drives) -> driven (inside) -> SUMO again (outside)
    phases = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert phases == ["observed", "driven", "sumo"], phases
    step = 1.0 + 25.0 * 0.1  # slack: how far a vehicle moves in one step, plus a metre
    for state, dist, speed_mode, lc_mode, _ in trace:
        if state == "observed":
            assert RADIUS - step < dist <= RADIUS + AIRLOCK + step
            assert (speed_mode, lc_mode) == SUMO_MODES  # SUMO drives it still
        elif state == "driven":
            assert dist <= RADIUS + step
            assert (speed_mode, lc_mode) == own  # the zoo agent's commands, through the egos' controller
    after = [t for t in trace if t[0] == "sumo"]
    assert after[0][1] > RADIUS - step
    assert all((t[2], t[3]) == SUMO_MODES for t in after)  # SUMO's own modes restored
    # its route is the one it had: the same edges ahead, and it keeps driving along them
    now = tuple(libsumo.vehicle.getRoute(target))
    assert now == route[len(route) - len(now) :] and now[-1] == route[-1]
    assert after[-1][4] > after[0][4] or libsumo.vehicle.getSpeed(target) > 1.0
    assert target in libsumo.vehicle.getIDList()  # never lost
    stats = env.social_stats()
    assert stats["captured"] >= 1 and stats["released"] >= 1 and stats["lost"] == 0


def test_vehicles_inside_are_driven_by_the_bubble_agent(make, braking_agent):
    env = make("loop", seed=0, bubbles=[{**BUBBLE, "agent": "always_brake-v0"}])
    obs, _ = env.reset(seed=0)
    policy = keep_lane(env)
    slowed = 0
    for _ in range(300):
        obs, *_ = env.step(policy(obs))
        driven = [v for v, s in env.social_stats()["vehicles"].items() if s == "driven"]
        speeds = [libsumo.vehicle.getSpeed(v) for v in driven]
        slowed = max(slowed, sum(s < 3.0 for s in speeds))
    assert slowed >= 1  # always slow_down: vehicles inside come (nearly) to a stop
    assert braking_agent.calls and max(braking_agent.calls) >= 2  # one batched call for several vehicles


def test_routes_of_captured_vehicles_are_forgotten_between_episodes_past_a_limit(make, monkeypatch):
    from marl_drive.envs.core import social

    env = make("loop", seed=0, bubbles=[BUBBLE])
    fleet = env.core.social

    def run_until_captured():
        obs, _ = env.reset(seed=0)
        policy = keep_lane(env)
        for _ in range(300):
            obs, *_ = env.step(policy(obs))
            if env.social_stats()["driven"] >= 1:
                return
        pytest.fail("the bubble drove nothing in 300 steps")

    run_until_captured()
    routes = len(fleet.library)
    assert routes > fleet.n_placed_routes  # the captured vehicles' routes were added
    env.reset(seed=1)
    assert len(fleet.library) == routes, "under the limit the routes are kept"
    monkeypatch.setattr(social, "MAX_CAPTURED_ROUTES", 0)
    env.reset(seed=1)
    assert len(fleet.library) == fleet.n_placed_routes
    run_until_captured()  # captured again, with rows added afresh
    driven = np.flatnonzero(fleet.state == social.DRIVEN)
    assert driven.size
    for s in driven.tolist():  # each driven vehicle's row holds its own route
        assert fleet.library.row[fleet.saved_route[s]] == fleet.path_of[s]
        assert fleet.saved_route[s] == tuple(libsumo.vehicle.getRoute(fleet.ids[s]))


def test_capacity_and_vehicle_types_limit_what_a_bubble_takes(make):
    big = {
        "zone": {"polygon": [[40, -90], [160, -90], [160, 90], [40, 90]]},
        "airlock": 20.0,
        "agent": "keep_lane-v0",
        "capacity": 2,
        "vtypes": ["van"],
    }
    env = make("loop", seed=1, density=40.0, bubbles=[big])
    obs, _ = env.reset(seed=1)
    policy = keep_lane(env)
    most = 0
    for _ in range(300):
        obs, *_ = env.step(policy(obs))
        held = env.social_stats()["vehicles"]
        assert len(held) <= 2
        assert all(libsumo.vehicle.getTypeID(v) == "van" for v in held)
        most = max(most, len(held))
    assert most == 2 and env.social_stats()["captured"] > 2
    # every type when none is named: cars too
    env = make("loop", seed=1, density=40.0, bubbles=[{**big, "vtypes": None, "capacity": 30}])
    obs, _ = env.reset(seed=1)
    types = set()
    for _ in range(150):
        obs, *_ = env.step(keep_lane(env)(obs))
        types |= {libsumo.vehicle.getTypeID(v) for v in env.social_stats()["vehicles"]}
    assert "car" in types


def test_a_moving_bubble_follows_its_ego_and_never_takes_an_ego(make):
    follow = {
        "zone": {"circle": [0.0, 0.0, 20.0], "follow": "ego_1"},
        "airlock": 10.0,
        "agent": "keep_lane-v0",
        "capacity": 20,
    }
    env = make("loop", n_agents=2, seed=0, density=30.0, bubbles=[follow])
    obs, _ = env.reset(seed=0)
    policy = keep_lane(env)
    taken = set()
    for _ in range(200):
        obs, *_ = env.step(policy(obs))
        held = env.social_stats()["vehicles"]
        assert not set(held) & {"ego_0", "ego_1"}
        ex, ey = libsumo.vehicle.getPosition("ego_1")
        for v in held:
            x, y = libsumo.vehicle.getPosition(v)
            assert np.hypot(x - ex, y - ey) <= 20.0 + 10.0 + 10.0  # zone + airlock, front bumpers, one step
        taken |= set(held)
    assert len(taken) >= 2, "the ego's bubble took no vehicles along the way"


@pytest.mark.parametrize("action", ["lane", "continuous"])
def test_social_agents_placed_from_the_start(make, action):
    env = make("loop", n_agents=2, seed=0, action=action, social_agents=[{"agent": "keep_lane-v0", "count": 3}])
    assert env.possible_agents == ["ego_0", "ego_1"]
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == {"ego_0", "ego_1"}
    social = ["social_0", "social_1", "social_2"]
    assert env.social_stats()["vehicles"] == {v: "driven" for v in social}
    start = {v: libsumo.vehicle.getDistance(v) for v in social}
    own = (0, 0) if action == "continuous" else SAFETY_MODES["on"]
    assert all((libsumo.vehicle.getSpeedMode(v), libsumo.vehicle.getLaneChangeMode(v)) == own for v in social)
    policy = keep_lane(env)
    for _ in range(200):
        obs, *_ = env.step(policy(obs))
    stats = env.social_stats()
    assert stats["driven"] == 3 and stats["collision"] == stats["off_road"] == stats["lost"] == 0
    for v in social:  # keep_lane: along the ring, at most the speed limit
        assert 100.0 < libsumo.vehicle.getDistance(v) - start[v] < 20.0 * 20.0 + 1.0
        assert libsumo.vehicle.getRoadID(v).startswith(("ring_", ":"))


def test_social_agents_are_driven_by_their_zoo_agent(make, braking_agent):
    env = make(
        "merge", seed=0, social_agents=[{"agent": "always_brake-v0", "count": 2}, {"agent": "keep_lane-v0", "count": 1}]
    )
    obs, _ = env.reset(seed=0)
    braking_agent.calls.clear()
    for _ in range(100):
        obs, *_ = env.step({"ego_0": 0})
    assert set(braking_agent.calls) == {2}  # one call per step for both of its vehicles
    speeds = {v: libsumo.vehicle.getSpeed(v) for v in ("social_0", "social_1", "social_2")}
    assert speeds["social_0"] < 1.0 and speeds["social_1"] < 1.0 and speeds["social_2"] > 5.0


def test_social_vehicles_reaching_their_goal_leave_and_are_counted_apart(make):
    env = make("merge", seed=0, episode_steps=600, social_agents=[{"agent": "keep_lane-v0", "count": 2}])
    obs, _ = env.reset(seed=0)
    finished = {}
    for _ in range(600):
        # the ego dawdles (slow_down), so the episode outlasts the social vehicles
        obs, rewards, terms, truncs, infos = env.step({a: SLOW_DOWN for a in env.agents})
        assert set(infos) <= {"ego_0"}  # infos hold the egos only
        finished.update({v: e for v, e in env.social_stats()["events"].items() if "reached_goal" in e})
        if not env.agents or len(finished) == 2:
            break
    stats = env.social_stats()
    assert stats["reached_goal"] == 2 and set(finished) == {"social_0", "social_1"}
    assert stats["driven"] == 0


CENTRE_BUBBLE = {"zone": {"circle": [0.0, 0.0, 40.0]}, "airlock": 15.0, "agent": "sumo-v0", "capacity": 20}


@pytest.mark.parametrize(
    "scenario, settings, seed, steps",
    [
        ("loop", dict(n_agents=2, bubbles=[{**BUBBLE, "agent": "sumo-v0"}]), 3, 60),
        # egos without safety checks crash into traffic, and vehicles the bubble holds are hit
        ("intersection", dict(n_agents=4, safety="off", bubbles=[CENTRE_BUBBLE]), 0, 60),
        ("roundabout", dict(n_agents=4, safety="off", bubbles=[CENTRE_BUBBLE]), 2, 150),
    ],
)
def test_a_sumo_bubble_is_a_control_run(make, scenario, settings, seed, steps):
    """With sumo-v0 a bubble changes nothing: every vehicle is where it is in the same run
    without the bubble, step by step, and the egos' observations, rewards and infos are the
    same, also where vehicles the bubble holds collide (SUMO keeps them, as it keeps
    vehicles outside the bubble)."""

    def run(**kw):
        env = make(scenario, seed=seed, **kw)
        obs, _ = env.reset(seed=seed)
        out, traffic, crashed = [obs], [], set()
        for _ in range(steps):
            if not env.agents:
                break
            out.append(env.step({a: 0 for a in env.agents}))
            traffic.append({v: libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList()})
            crashed |= {v for v, e in env.social_stats().get("events", {}).items() if "collision" in e}
        return out, traffic, env.social_stats(), crashed

    plain, plain_traffic, _, _ = run(**{k: v for k, v in settings.items() if k != "bubbles"})
    bubbled, traffic, stats, crashed = run(**settings)
    assert stats["captured"] >= 1
    if scenario != "loop":
        assert stats["collision"] >= 1 and crashed, "no vehicle the bubble held collided: the test proves little"
    assert len(plain_traffic) == len(traffic)
    for k, (a, b) in enumerate(zip(plain_traffic, traffic, strict=False)):
        assert a == b, f"step {k + 1}: traffic differs; only without the bubble: {sorted(set(a) - set(b))}"
    assert_obs_equal(plain[0]["ego_0"], bubbled[0]["ego_0"])
    for a, b in zip(plain[1:], bubbled[1:], strict=True):
        for agent in a[0]:
            assert_obs_equal(a[0][agent], b[0][agent], agent)
        assert a[1:] == b[1:]


def test_captured_vehicles_keep_to_red_lights_and_right_of_way_unless_told_otherwise(make):
    """At the signalised crossing, vehicles a keep_lane-v0 bubble drives (lane actions) take
    SUMO's safety checks by default (social_safety="on"), whatever the egos' safety: none
    crashes; with the egos' relaxed modes they run red lights and crash."""

    def collisions(**kw):
        env = make(
            "intersection",
            seed=0,
            safety="relaxed",
            episode_steps=300,
            bubbles=[{"zone": {"circle": [0.0, 0.0, 40.0]}, "airlock": 15.0, "agent": "keep_lane-v0", "capacity": 20}],
            **kw,
        )
        env.reset(seed=0)
        captured = crashed = 0
        for _ in range(2):  # two episodes (the ego's ends at its goal)
            while env.agents:
                env.step({a: 0 for a in env.agents})
            stats = env.social_stats()
            captured, crashed = captured + stats["captured"], crashed + stats["collision"]
            env.reset()
        return captured, crashed

    captured, crashed = collisions()
    assert captured >= 20 and crashed == 0
    captured, crashed = collisions(social_safety="relaxed")
    assert captured >= 20 and crashed >= 1


@pytest.mark.parametrize(
    "scenario, zone", [("loop", {"circle": [*CENTRE, 20.0]}), ("intersection", {"circle": [0.0, 0.0, 20.0]})]
)
def test_a_slot_refilled_as_its_vehicle_vanishes_starts_without_its_events(make, scenario, zone):
    """A held vehicle vanishes (removed from SUMO) while another waits in the airlock of a
    full bubble: in the same update its slot takes the waiting vehicle, which is reported,
    and observed, without the lost vehicle's events."""

    @zoo.register("recording-v0", actions="lane", observations=("ego", "events"))
    class Recording(zoo.ZooAgent):
        seen = []

        def act(self, obs):
            Recording.seen.append(np.array(obs["events"]))
            return np.full(zoo.batch_size(obs), SLOW_DOWN, np.int64)

    airlock = 40.0
    env = make(
        scenario,
        seed=0,
        density=30.0,
        episode_steps=1000,
        bubbles=[{"zone": zone, "airlock": airlock, "agent": "recording-v0", "capacity": 1}],
    )
    env.reset(seed=0)
    fleet, centre, radius = env.core.social, zone["circle"][:2], zone["circle"][2]

    def centre_distance(vid):
        x, y = libsumo.vehicle.getPosition(vid)
        return float(np.hypot(x - centre[0], y - centre[1]))

    for _ in range(400):
        env.step({a: 0 for a in env.agents})
        held = fleet.ids[0]
        waiting = [
            v
            for v in libsumo.vehicle.getIDList()
            if v != held and not v.startswith("ego_") and radius + 8.0 < centre_distance(v) < radius + airlock - 8.0
        ]
        if held is not None and fleet.state[0] == 2 and waiting:
            break
    else:
        pytest.fail("never a driven vehicle with another waiting in the airlock")
    libsumo.vehicle.remove(held)
    Recording.seen.clear()
    env.step({a: 0 for a in env.agents})
    stats = env.social_stats()
    assert stats["lost"] == 1 and stats["events"][held] == ["lost"]
    new = fleet.ids[0]
    assert new is not None and new != held and stats["vehicles"] == {new: "observed"}
    assert new not in stats["events"], stats["events"]
    assert len(Recording.seen) == 1 and not Recording.seen[0].any(), Recording.seen


def test_parallel_api_with_bubbles_and_social_agents(make):
    env = make("loop", n_agents=2, seed=0, bubbles=[BUBBLE], social_agents=[{"agent": "random-v0", "count": 2}])
    parallel_api_test(env, num_cycles=100)


@pytest.mark.parametrize(
    "settings, message",
    [
        (
            {"bubbles": [{**BUBBLE, "agent": "keep_lan-v0"}]},
            r"bubbles\[0\].agent: unknown zoo agent 'keep_lan-v0' "
            r"\(did you mean 'keep_lane-v0'\?\); registered: \[",
        ),
        ({"social_agents": [{"agent": "nobody-v0"}]}, r"social_agents\[0\].agent: unknown zoo agent 'nobody-v0'"),
        ({"bubbles": [{**BUBBLE, "agent": "keep_lane"}]}, "no version"),
    ],
)
def test_bad_zoo_names_are_named_before_sumo_starts(settings, message):
    """EnvConfig does not consult the zoo (it is above the env); make_core checks the names."""
    EnvConfig(**settings)
    with pytest.raises(ValueError, match=message):
        make_core("loop", **settings)
    assert not libsumo.simulation.isLoaded()


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"bubbles": [{**BUBBLE, "zone": {"circle": [1, 2]}}]}, r"circle=\[1, 2\]: must be \[x, y, radius\]"),
        ({"bubbles": [{**BUBBLE, "zone": {"circle": [1, 2, -5]}}]}, "radius=-5: must be > 0"),
        ({"bubbles": [{**BUBBLE, "zone": {"square": [1, 2, 3]}}]}, r"needs exactly one of \['circle', 'polygon'\]"),
        ({"bubbles": [{**BUBBLE, "zone": {"polygon": [[0, 0], [1, 1]]}}]}, "at least 3"),
        ({"bubbles": [{**BUBBLE, "zone": {"polygon": [[0, 0], [1, 1], [2, 2]]}}]}, "has no area"),
        ({"bubbles": [{**BUBBLE, "zone": {"circle": [0, 0, 5], "follow": "ego_4"}}]}, "follow='ego_4': no such ego"),
        (
            {"bubbles": [{**BUBBLE, "zone": {"polygon": [[0, 0], [1, 0], [0, 1]], "follow": "ego_0"}}]},
            "only a circle can follow",
        ),
        ({"bubbles": [{**BUBBLE, "capacity": 0}]}, "capacity=0: must be an integer >= 1"),
        ({"bubbles": [{**BUBBLE, "airlock": -1}]}, "airlock=-1: must be > 0"),
        ({"bubbles": [{**BUBBLE, "airlock": 0}]}, "airlock=0: must be > 0"),
        ({"bubbles": [{**BUBBLE, "vtypes": [3]}]}, "vtypes=.*list of SUMO vType ids"),
        ({"bubbles": [{**BUBBLE, "size": 3}]}, r"bubbles\[0\]: unknown key\(s\) \['size'\]"),
        ({"bubbles": {"zone": {"circle": [0, 0, 1]}}}, "bubbles=.*must be a list"),
        ({"social_agents": [{"agent": "keep_lane-v0", "count": 0}]}, "count=0"),
        ({"social_safety": "strict"}, r"social_safety='strict' is not known; choose one of \['on', 'relaxed', 'off'\]"),
    ],
)
def test_bad_settings_give_clear_errors(settings, message):
    with pytest.raises(ValueError, match=message):
        EnvConfig(**settings)


def test_an_agent_that_cannot_drive_the_env_action_type(make, braking_agent):
    with pytest.raises(
        ValueError,
        match=r"bubbles\[0\].agent: zoo agent 'always_brake-v0' cannot emit "
        r"'continuous' actions .*it emits \['lane'\]",
    ):
        make("loop", action="continuous", bubbles=[{**BUBBLE, "agent": "always_brake-v0"}])
    assert not libsumo.simulation.isLoaded()

    @zoo.register("wrong_shape-v0", actions="lane")
    class WrongShape(zoo.ZooAgent):
        def act(self, obs):
            return np.zeros((zoo.batch_size(obs), 2), np.int64)

    env = make("loop", social_agents=[{"agent": "wrong_shape-v0"}])
    with pytest.raises(ValueError, match="zoo agent 'wrong_shape-v0' driving social vehicles: expected 1 lane"):
        env.reset(seed=0)


def test_social_missions_from_the_scenario_and_their_errors(make):
    from marl_drive import scenarios

    given = [{"route": ["main_in", "accel", "main_out"], "start_lane": 1, "start_pos": 50.0, "goal_pos": 100.0}]
    env = make("merge", seed=0, social_missions=given, social_agents=[{"agent": "keep_lane-v0"}])
    env.reset(seed=0)
    assert libsumo.vehicle.getRoute("social_0") == ("main_in", "accel", "main_out")
    assert libsumo.vehicle.getLaneIndex("social_0") == 1
    with pytest.raises(scenarios.ScenarioError, match="1 social_missions given for 2 social vehicles"):
        scenarios.build("merge", 1, n_social=2, social_missions=given)
    with pytest.raises(scenarios.ScenarioError, match="need social_missions= too"):
        scenarios.build("merge", 1, n_social=1, missions=[given[0] | {"start_pos": 150.0}])


@pytest.fixture(scope="module")
def ppo_against_social_agents(tmp_path_factory):
    """A short PPO run (collecting in the test's process) with 2 social agents placed from
    the start and a bubble; every SocialFleet step of the training env is recorded."""
    from marl_drive.envs.core import social
    from marl_drive.train import train_from_config
    from marl_drive.train.common import spec_env
    from test_train_algorithms import fast_config

    cfg = fast_config(
        tmp_path_factory.mktemp("social"),
        "ppo",
        "env.n_agents=2",
        "env.overrides={social_agents: [{agent: keep_lane-v0, count: 2}], "
        "bubbles: [{zone: {circle: [100, 0, 30]}, airlock: 10, agent: random-v0, capacity: 5}]}",
    )
    env = spec_env(cfg)  # the training env has them
    assert [g.count for g in env.core.config.social_agents] == [2] and len(env.core.config.bubbles) == 1
    env.close()
    steps, commands = [], []
    update, apply = social.SocialFleet.update, social.SocialFleet.apply

    def recording_update(self, table, report):
        update(self, table, report)
        steps.append(
            {
                "driven": {v for v, state in self.vehicles().items() if state == "driven"},
                "driven_steps": self.stats["driven_steps"],
            }
        )

    def recording_apply(self):
        driven = (self.state == social.DRIVEN) & ~self.sumo_driven
        commands.append({self.ids[s] for s in np.flatnonzero(driven).tolist()})
        apply(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(social.SocialFleet, "update", recording_update)
        mp.setattr(social.SocialFleet, "apply", recording_apply)
        result = train_from_config(cfg)
    assert not libsumo.simulation.isLoaded()
    return result, steps, commands


def test_ppo_trains_against_social_agents(ppo_against_social_agents):
    result, steps, commands = ppo_against_social_agents
    assert result["counters"].iterations == 2 and result["counters"].frames == 32
    # the training env's social vehicles were driven by their zoo agent all along: one fleet
    # update per env step (and one at reset), both placed vehicles driven at every one of them
    assert len(steps) >= 32, len(steps)
    assert all({"social_0", "social_1"} <= s["driven"] for s in steps), [sorted(s["driven"]) for s in steps]
    assert all(s["driven_steps"] >= 2 for s in steps)
    # and their zoo agent's actions were sent to SUMO for both of them, step after step
    assert len(commands) >= 32 and all({"social_0", "social_1"} <= c for c in commands)


def test_ppo_training_metrics_report_the_social_vehicles(ppo_against_social_agents):
    result, _, _ = ppo_against_social_agents
    logged = {p.stem for p in (Path(result["run_dir"]) / "csv" / "scalars").glob("*.csv")}
    assert result["social_driven_per_step"] >= 2.0  # the two placed vehicles every step, and captured ones
    assert {"social_driven_per_step", "social_collision"} <= logged


def test_eval_reports_social_vehicles_apart_from_the_egos(tmp_path):
    import json

    from marl_drive.train.cli import evaluate

    out = tmp_path / "eval.json"
    assert (
        evaluate(
            [
                "policy=keep_lane",
                "scenario=loop",
                "env.n_agents=2",
                "episodes=2",
                "video=false",
                "scenario.params.episode_steps=100",
                "env.overrides={social_agents: [{agent: keep_lane-v0, count: 3}]}",
                f"out={out}",
            ]
        )
        == 0
    )
    summary = json.loads(out.read_text())
    assert all(len(r["agents"]) == 2 for r in summary["results"])  # egos only
    per_episode = [r["social"] for r in summary["results"]]
    for s, r in zip(per_episode, summary["results"], strict=True):  # 3 vehicles driven every step (and at reset)
        assert 3 * r["steps"] <= s["driven_steps"] <= 3 * (r["steps"] + 1)
    assert summary["social"]["driven_steps"] == sum(s["driven_steps"] for s in per_episode)
    assert summary["social"]["max_driven"] == 3 and summary["social"]["collision"] == 0
    assert not libsumo.simulation.isLoaded()
