"""Continuous and steering-rate control: the bicycle model driving real SUMO vehicles,
collisions and off-road decided by our own geometry."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from conftest import BUILTINS, EGO
from marl_drive.scenarios import Mission

DYNAMIC = ("continuous", "actuator_dynamic")
MAIN = ("main_in", "accel", "main_out")  # the merge's straight main road, along +x
EMPTY = dict(density=0.0, flow_rate=0.0, ramp_flow_rate=0.0)  # no background traffic


def act(throttle=0.0, brake=0.0, steer=0.0):
    return np.array([throttle, brake, steer], np.float32)


@pytest.mark.parametrize("action", DYNAMIC)
@pytest.mark.parametrize("scenario", BUILTINS)
def test_parallel_api(make, scenario, action):
    env = make(scenario, n_agents=2, seed=0, action=action)
    parallel_api_test(env, num_cycles=150)


def test_action_space(make):
    env = make("merge", action="actuator_dynamic", max_steering_rate=0.8)
    space = env.action_space("ego_0")
    assert space.shape == (3,)
    assert space.low.tolist() == pytest.approx([0, 0, -0.8]) and space.high.tolist() == pytest.approx([1, 1, 0.8])
    env = make("merge", action="continuous")
    assert env.action_space("ego_0").low.tolist() == [0, 0, -1]


def test_full_throttle_accelerates_along_the_lane(make):
    env = make(
        "merge",
        n_agents=1,
        seed=0,
        action="continuous",
        **EMPTY,
        missions=[Mission(MAIN, start_lane=0, start_pos=50.0, goal_pos=300.0)],
    )
    obs, _ = env.reset(seed=0)
    start = obs["ego_0"]["ego"].copy()
    speeds = []
    for _ in range(50):
        obs, rewards, terms, truncs, infos = env.step({"ego_0": act(throttle=1.0)})
        assert not terms["ego_0"] and not truncs["ego_0"]
        speeds.append(obs["ego_0"]["ego"][EGO["speed"]])
        assert rewards["ego_0"] > 0  # progress along the route
    accel = 3.0  # the default ego vType's
    assert speeds[-1] == pytest.approx(50 * 0.1 * accel, rel=1e-3)
    assert np.all(np.diff(speeds) > 0)
    end = obs["ego_0"]["ego"]
    assert end[EGO["y"]] == pytest.approx(start[EGO["y"]], abs=1e-3)  # straight ahead
    gained = end[EGO["route_progress"]] - start[EGO["route_progress"]]
    assert gained == pytest.approx(end[EGO["x"]] - start[EGO["x"]], abs=0.05)
    assert gained == pytest.approx(0.5 * accel * 5.0**2, rel=0.02)
    assert abs(end[EGO["lateral_offset"]]) < 0.05 and end[EGO["lane_index"]] == 0


def test_steering_hard_off_the_road_gives_off_road(make):
    env = make(
        "merge",
        n_agents=2,
        seed=0,
        action="continuous",
        **EMPTY,
        missions=[
            Mission(MAIN, start_lane=0, start_pos=50.0, goal_pos=300.0, start_speed=10.0),
            Mission(MAIN, start_lane=1, start_pos=150.0, goal_pos=300.0),
        ],
    )
    env.reset(seed=0)
    for step in range(40):  # noqa: B007 - read after the loop: the step the ego left the road
        obs, rewards, terms, truncs, infos = env.step(
            {a: act(throttle=0.3, steer=-1.0 if a == "ego_0" else 0.0) for a in env.agents}
        )
        if "ego_0" not in env.agents:
            break
    assert terms["ego_0"] and not truncs["ego_0"]
    assert infos["ego_0"]["events"]["off_road"]
    assert rewards["ego_0"] < -10  # the off-road penalty
    assert env.agents == ["ego_1"]  # the other ego drives on
    assert step < 30
    # the ego was ended while still close to the road: SUMO never lost it
    assert obs["ego_0"]["ego"][EGO["y"]] > -3 * 3.2 - 5.0


def test_driving_into_a_stopped_vehicle_gives_collision(make):
    env = make(
        "merge",
        n_agents=2,
        seed=0,
        action="continuous",
        **EMPTY,
        missions=[
            Mission(MAIN, start_lane=0, start_pos=60.0, goal_pos=300.0),
            Mission(MAIN, start_lane=0, start_pos=110.0, goal_pos=300.0),
        ],
    )
    env.reset(seed=0)
    for _ in range(100):
        obs, rewards, terms, truncs, infos = env.step(
            {a: act(throttle=1.0) if a == "ego_0" else act(brake=1.0) for a in env.agents}
        )
        if not env.agents or len(env.agents) < 2:
            break
    assert terms["ego_0"] and infos["ego_0"]["events"]["collision"]
    assert terms["ego_1"] and infos["ego_1"]["events"]["collision"]  # it was hit
    gap = obs["ego_1"]["ego"][EGO["x"]] - obs["ego_0"]["ego"][EGO["x"]]
    assert gap <= 5.0 + 0.1  # the boxes (5 m long) touch, checked by geometry, not SUMO's minGap
    assert rewards["ego_0"] < 0


def test_no_collision_when_apart(make):
    env = make(
        "merge",
        n_agents=2,
        seed=0,
        action="continuous",
        **EMPTY,
        missions=[
            Mission(MAIN, start_lane=0, start_pos=60.0, goal_pos=300.0),
            Mission(MAIN, start_lane=1, start_pos=60.0, goal_pos=300.0),
        ],
    )
    env.reset(seed=0)
    for _ in range(60):  # side by side in neighbouring lanes, 3.2 m apart: no overlap
        obs, rewards, terms, truncs, infos = env.step({a: act(throttle=0.5) for a in env.agents})
        assert not any(terms.values())


def test_zero_steering_rate_keeps_the_steering_angle(make):
    env = make("loop", n_agents=1, seed=0, action="actuator_dynamic", **{"density": 0.0})
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step({"ego_0": act(throttle=0.2, steer=0.5)})
    angle = obs["ego_0"]["ego"][EGO["steering"]]
    assert angle == pytest.approx(3 * 0.1 * 0.5, abs=1e-6)
    for _ in range(10):
        obs, *_ = env.step({"ego_0": act(throttle=0.2, steer=0.0)})
        assert obs["ego_0"]["ego"][EGO["steering"]] == pytest.approx(angle, abs=1e-6)
    obs, *_ = env.step({"ego_0": act(throttle=0.2, steer=-0.8)})
    assert obs["ego_0"]["ego"][EGO["steering"]] == pytest.approx(angle - 0.08, abs=1e-6)


def test_steering_turns_the_ego_left(make):
    env = make(
        "merge",
        n_agents=1,
        seed=0,
        action="continuous",
        **EMPTY,
        missions=[Mission(MAIN, start_lane=0, start_pos=50.0, goal_pos=300.0, start_speed=8.0)],
    )
    env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step({"ego_0": act(throttle=0.1, steer=0.3)})
    ego = obs["ego_0"]["ego"]
    assert ego[EGO["heading"]] > 0.05 and ego[EGO["yaw_rate"]] > 0
    assert ego[EGO["lateral_offset"]] > 0  # drifted to the left of its lane centre


def test_bad_continuous_actions(make):
    env = make("merge", n_agents=2, seed=0, action="continuous")
    env.reset(seed=0)
    for bad in (
        act(throttle=1.5),
        act(steer=-2.0),
        np.array([np.nan, 0, 0], np.float32),
        np.zeros(2, np.float32),
        1,
        "x",
    ):
        with pytest.raises(ValueError, match="ego_1"):
            env.step({"ego_0": act(), "ego_1": bad})
    obs, *_ = env.step({"ego_0": act(), "ego_1": act()})  # still usable
    assert set(obs) == {"ego_0", "ego_1"}


def test_background_traffic_reacts_to_a_placed_ego(make):
    """A SUMO vehicle behind a stopped continuous ego brakes instead of driving through it."""
    env = make(
        "merge",
        n_agents=1,
        seed=0,
        action="continuous",
        density=0.0,
        flow_rate=600.0,
        lanes=1,
        ramp_flow_rate=0.0,
        missions=[Mission(MAIN, start_lane=0, start_pos=120.0, goal_pos=300.0)],
    )
    env.reset(seed=0)
    for _ in range(300):
        obs, rewards, terms, truncs, infos = env.step({"ego_0": act(brake=1.0)})
        assert not terms["ego_0"], infos["ego_0"]["events"]
    feats, mask = obs["ego_0"]["neighbors"]["features"], obs["ego_0"]["neighbors"]["mask"]
    behind = feats[mask.astype(bool)]
    behind = behind[(behind[:, 0] < 0) & (np.abs(behind[:, 1]) < 1.0)]
    assert len(behind) > 0  # traffic queued behind the ego, in its lane
    assert behind[:, 3].max() < 0.5  # and stopped


def test_speeding_costs_the_metres_above_the_speed_limit(make):
    """Above the lane's limit each metre costs twice with the `speeding` term (default -2):
    the reward is the progress less 2 x the excess speed x dt, so full throttle past the
    limit earns less than the limit."""
    mission = [Mission(MAIN, start_lane=0, start_pos=10.0)]
    traces = {}
    for weights in ({}, {"speeding": 0.0}):
        env = make("merge", n_agents=1, seed=0, action="continuous", **EMPTY, missions=mission, reward_weights=weights)
        obs, _ = env.reset(seed=0)
        prev = float(obs["ego_0"]["ego"][EGO["route_progress"]])
        rows = []
        for _ in range(130):
            obs, rewards, terms, truncs, _ = env.step({"ego_0": act(throttle=1.0)})
            assert not terms["ego_0"] and not truncs["ego_0"]
            e = obs["ego_0"]["ego"]
            now = float(e[EGO["route_progress"]])
            rows.append((rewards["ego_0"], now - prev, float(e[EGO["speed"]] - e[EGO["speed_limit"]])))
            prev = now
        traces[bool(weights)] = rows
    over = [r for r in traces[False] if r[2] > 0.1]
    assert len(over) > 20, "the ego never got past the limit: nothing was tested"
    for reward, gained, excess in traces[False]:
        assert reward == pytest.approx(gained - 2.0 * max(excess, 0.0) * env.core.dt, abs=1e-3)
    for reward, gained, _ in traces[True]:
        assert reward == pytest.approx(gained, abs=1e-3)
