"""Behaviour in real SUMO traffic: collisions, lane changes, speed, progress, goals, time
limits, episode ends, in-place resets, determinism, custom rewards and done criteria, and
the neighbour and waypoint observations.
"""

from __future__ import annotations

import math
from itertools import pairwise

import libsumo
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from conftest import (
    BLOCKER_POS,
    BUILTINS,
    CHANGE_LEFT,
    CHANGE_RIGHT,
    EGO,
    KEEP_LANE,
    NEIGHBOR,
    ROAD_LENGTH,
    SLOW_DOWN,
    WAYPOINT,
    WP_LANE,
    assert_obs_equal,
    flat_obs,
    random_policy,
    road_mission,
    run_episode,
)


def ego(obs, agent="ego_0", field=None):
    row = obs[agent]["ego"]
    return row if field is None else float(row[EGO[field]])


# --------------------------------------------------------------------- stopped vehicle ahead


@pytest.mark.parametrize("lanes", [1, 2])
def test_keep_lane_into_a_stopped_vehicle_collides_with_safety_off(make, straight_road, lanes):
    """The ego keeps lane 0 at full speed towards a vehicle stopped on lane 0: it crashes."""
    env = make(
        straight_road(lanes).blocked,
        n_agents=1,
        missions=[road_mission(lane=0)],
        safety="off",
        episode_steps=300,
        seed=0,
    )
    episode = run_episode(env, KEEP_LANE, record=True)
    lanes_driven = {ego(t[1], field="lane_index") for t in episode.trace}
    assert lanes_driven == {0.0}, (
        f"keep_lane left lane 0 (lanes seen: {sorted(lanes_driven)}): SUMO changed lanes on its own "
        "to pass the stopped vehicle"
    )
    out = episode.outcomes["ego_0"]
    assert out.terminated and not out.truncated
    assert "collision" in out.events and "reached_goal" not in out.events
    final_obs = episode.trace[-1][1]["ego_0"]
    assert final_obs["events"][list(out.info["events"]).index("collision")] == 1
    assert -100.0 < out.reward < -90.0  # collision weight -100, plus at most a few metres of progress
    assert env.agents == []
    ids = libsumo.vehicle.getIDList()
    assert "ego_0" not in ids and "blocker" in ids  # the crashed ego was taken out of SUMO
    assert episode.steps < 100  # 130 m at ~20 m/s


def test_keep_lane_behind_a_stopped_vehicle_stops_with_safety_on(make, straight_road):
    env = make(
        straight_road(1).blocked, n_agents=1, missions=[road_mission(lane=0)], safety="on", episode_steps=200, seed=0
    )
    episode = run_episode(env, KEEP_LANE, record=True)
    out = episode.outcomes["ego_0"]
    assert out.truncated and not out.terminated and out.events == {"reached_max_steps"}
    assert episode.steps == 200
    assert not any(t[5]["ego_0"]["events"]["collision"] for t in episode.trace)
    last = episode.trace[-1][1]
    assert ego(last, field="speed") < 0.1
    front = ego(last, field="route_progress")
    assert BLOCKER_POS - 5.0 - 10.0 < front < BLOCKER_POS - 5.0  # stopped behind the 5 m blocker


def test_terminated_wins_over_the_time_limit_on_the_same_step(make, straight_road):
    """A crash on the last allowed step is a termination, never also a truncation."""
    mission = [road_mission(lane=0)]
    env = make(straight_road(1).blocked, n_agents=1, missions=mission, safety="off", seed=0)
    crash_step = run_episode(env, KEEP_LANE).outcomes["ego_0"].step
    env = make(
        straight_road(1).blocked,
        n_agents=1,
        missions=mission,
        safety="off",
        seed=0,
        episode_steps=crash_step,
        reward_weights={"time_out": -1000.0},
    )
    out = run_episode(env, KEEP_LANE).outcomes["ego_0"]
    assert out.step == crash_step
    assert {"collision", "reached_max_steps"} <= out.events
    assert out.terminated and not out.truncated
    assert -100.0 < out.reward < -90.0  # the crash is paid, not also the time-out


def test_a_terminal_time_limit_fails_the_ego_and_time_left_counts_down(make, straight_road):
    """done_on reached_max_steps: an ego still driving at the limit is terminated (no
    bootstrapping through it) and pays `time_out`; `time_left` falls from 1 to 0."""
    env = make(
        straight_road(1).blocked,
        n_agents=1,
        missions=[road_mission(lane=0)],
        safety="on",
        episode_steps=60,
        seed=0,
        observations=("ego", "time_left"),
        done_on={"reached_max_steps": True},
        reward_weights={"time_out": -7.0},
    )
    episode = run_episode(env, KEEP_LANE, record=True)
    out = episode.outcomes["ego_0"]
    assert out.terminated and not out.truncated and out.events == {"reached_max_steps"}
    assert episode.steps == 60
    left = [episode.reset_obs["ego_0"]["time_left"][0]] + [t[1]["ego_0"]["time_left"][0] for t in episode.trace]
    assert left == pytest.approx(1 - np.arange(61) / 60)
    gained = ego(episode.trace[-1][1], field="route_progress") - ego(episode.trace[-2][1], field="route_progress")
    assert out.reward == pytest.approx(-7.0 + gained, abs=1e-4)


# ---------------------------------------------------------------------------- lane actions


def _drive(env, actions, seed=0):
    """Reset, apply the list of actions to ego_0, return the observations after each step."""
    obs, _ = env.reset(seed=seed)
    seen = [obs]
    for a in actions:
        obs, *_ = env.step({"ego_0": a})
        seen.append(obs)
    return seen


def test_change_lane_left_and_right_on_the_loop(make):
    env = make("loop", n_agents=1, seed=0)
    assert env.core.built.missions[0].start_lane == 0
    left = [ego(o, field="lane_index") for o in _drive(env, [KEEP_LANE] * 10 + [CHANGE_LEFT] * 10)]
    assert left[:11] == [0.0] * 11
    assert max(left) > 0 and all(b >= a for a, b in pairwise(left))
    assert left[-1] == 2.0  # the loop has three lanes; further left is not possible
    right = [ego(o, field="lane_index") for o in _drive(env, [KEEP_LANE] * 10 + [CHANGE_RIGHT] * 10)]
    assert right == [0.0] * 21  # no lane to the right of lane 0


def test_slow_down_reduces_speed(make):
    env = make("loop", n_agents=1, seed=0)
    warm = [KEEP_LANE] * 30
    keep = [ego(o, field="speed") for o in _drive(env, warm + [KEEP_LANE] * 15)]
    slow = [ego(o, field="speed") for o in _drive(env, warm + [SLOW_DOWN] * 15)]
    assert keep[:31] == slow[:31]  # identical until the actions differ
    assert keep[30] > 5.0
    for k in range(31, 46):
        assert slow[k] < keep[k]
        assert slow[k] < slow[k - 1] or slow[k] == 0.0
    assert slow[-1] < 0.5 * keep[30]


# ----------------------------------------------------------------------- progress and reward


def test_keep_lane_makes_route_progress_on_the_loop(make):
    env = make("loop", n_agents=2, seed=0, episode_steps=400)
    dt = env.core.dt
    episode = run_episode(env, KEEP_LANE, record=True)
    prev = {a: ego(episode.reset_obs, a, "route_progress") for a in env.possible_agents}
    for _, obs, rewards, *_ in episode.trace:
        for a in obs:
            now = ego(obs, a, "route_progress")
            delta = now - prev[a]
            assert delta == pytest.approx(ego(obs, a, "speed") * dt, abs=0.01)
            assert rewards[a] == pytest.approx(delta, abs=1e-3)  # no events: reward = progress
            prev[a] = now
    for a in env.possible_agents:
        assert prev[a] - ego(episode.reset_obs, a, "route_progress") > 100.0
        assert episode.returns[a] == pytest.approx(prev[a] - ego(episode.reset_obs, a, "route_progress"), rel=1e-3)


@pytest.mark.parametrize("name", BUILTINS)
def test_route_progress_tracks_the_distance_driven_through_junctions(make, name):
    """Every metre driven along the route counts once: no jumps back, no stalls on a
    junction (SUMO moves vehicles by speed * step length)."""
    env = make(name, n_agents=4, seed=0, safety="on")
    dt = env.core.dt
    episode = run_episode(env, KEEP_LANE, record=True)
    prev = {a: ego(episode.reset_obs, a, "route_progress") for a in env.possible_agents}
    bad = []
    for k, (_, obs, _, terms, _, infos) in enumerate(episode.trace):
        for a in obs:
            now = ego(obs, a, "route_progress")
            if not infos[a]["events"]["reached_goal"] or not terms[a]:
                expected = ego(obs, a, "speed") * dt
                if abs(now - prev[a] - expected) > 0.05:
                    bad.append(
                        f"step {k + 1} {a}: progress {prev[a]:.2f} -> {now:.2f} "
                        f"(+{now - prev[a]:.2f} m) while driving {expected:.2f} m"
                    )
            prev[a] = now
    assert not bad, f"{len(bad)} bad steps, e.g.: " + "; ".join(bad[:4])


def test_ego_on_the_merge_reaches_its_goal(make):
    env = make("merge", n_agents=1, seed=0, safety="on")
    episode = run_episode(env, KEEP_LANE)
    out = episode.outcomes["ego_0"]
    assert out.terminated and not out.truncated
    assert out.events == {"reached_goal"}
    assert out.info["distance_to_goal"] == 0.0
    assert out.reward > 15.0  # the goal bonus (20) plus the last metres
    assert out.step < env.core.built.episode_steps
    assert env.core.built.missions[0].route[0] == "ramp"  # it came in from the on-ramp


def test_all_egos_on_the_merge_reach_their_goals(make):
    env = make("merge", n_agents=3, seed=0, safety="on")
    episode = run_episode(env, KEEP_LANE)
    assert {a: o.events for a, o in episode.outcomes.items()} == {a: {"reached_goal"} for a in env.possible_agents}
    assert all(o.terminated for o in episode.outcomes.values())


# ---------------------------------------------------------------------------- custom network


def test_custom_grid_network_with_random_missions(make, grid_net):
    env = make(grid_net, n_agents=3, seed=1, episode_steps=300)
    missions = env.core.built.missions
    assert len(missions) == 3 and all(m.goal_pos is not None for m in missions)
    parallel_api_test(env, num_cycles=200)
    episode = run_episode(env, random_policy(2), seed=4)
    assert set(episode.outcomes) == set(env.possible_agents)
    env = make(grid_net, n_agents=3, seed=2, episode_steps=300)
    assert env.core.built.missions != missions  # another seed draws other missions


# --------------------------------------------------------------------------- episode ends


def test_time_limit_truncates_every_ego(make):
    env = make("loop", n_agents=4, seed=0, episode_steps=20)
    for seed in (0, 1):
        episode = run_episode(env, KEEP_LANE, seed=seed)
        assert episode.steps == 20
        for a in env.possible_agents:
            out = episode.outcomes[a]
            assert (out.step, out.truncated, out.terminated) == (20, True, False)
            assert out.events == {"reached_max_steps"}
        assert env.agents == []


@pytest.mark.parametrize("name", BUILTINS)
def test_random_driving_episode_ends_cleanly(make, name):
    """Under random actions with safety off every ego ends exactly once, terminated or
    truncated (never both), with an event that explains it."""
    env = make(name, n_agents=4, seed=0, safety="off", episode_steps=300)
    episode = run_episode(env, random_policy(3))
    assert set(episode.outcomes) == set(env.possible_agents)
    for a, out in episode.outcomes.items():
        assert out.terminated != out.truncated
        if out.terminated:
            assert out.events & {"collision", "off_road", "reached_goal"}, (a, out.events)
        else:
            assert out.events & {"reached_max_steps", "lost"}, (a, out.events)


def test_episode_ends_when_every_ego_is_done_and_done_actions_are_ignored(make):
    env = make("merge", n_agents=3, seed=0, safety="on")
    episode = run_episode(env, KEEP_LANE, seed=2, actions_for_done=True, record=True)
    ends = sorted(o.step for o in episode.outcomes.values())
    assert len(set(ends)) > 1  # the egos finish at different steps
    assert episode.steps == ends[-1] and env.agents == []
    for actions, *_ in episode.trace:
        assert set(actions) == set(env.possible_agents)  # done agents were sent actions too
    # a new episode with the same seed, without actions for done agents: the same ends
    episode2 = run_episode(env, KEEP_LANE, seed=2)
    assert {a: o.step for a, o in episode2.outcomes.items()} == {a: o.step for a, o in episode.outcomes.items()}
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: KEEP_LANE for a in env.possible_agents})


# ---------------------------------------------------------------------------- resets


def test_reset_reloads_in_place(make):
    env = make("loop", n_agents=2, seed=0)
    sim = env.core.sim
    first, _ = env.reset(seed=3)
    for k in range(40):
        obs, infos = env.reset(seed=3 if k % 2 else k)
        assert env.core.sim is sim and sim.running
        assert env.agents == env.possible_agents
        assert all(not any(i["events"].values()) for i in infos.values())
        assert libsumo.simulation.getTime() < 1.0  # the simulation clock started again
        if k % 2:
            for a in obs:
                assert_obs_equal(obs[a], first[a], f"reset {k}")
        env.step({a: k % 4 for a in env.agents})
    assert env.core.sim is sim


# ---------------------------------------------------------------------------- determinism


def _trajectory(env, seed, steps=80):
    episode = run_episode(env, random_policy(9), seed=seed, max_steps=steps, record=True)
    obs = [{a: flat_obs(o) for a, o in episode.reset_obs.items()}]
    obs += [{a: flat_obs(o) for a, o in t[1].items()} for t in episode.trace]
    rewards = [t[2] for t in episode.trace]
    return obs, rewards


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("name", BUILTINS)
def test_same_seed_same_actions_same_episode(make, name):
    env = make(name, n_agents=3, seed=0)
    obs1, rew1 = _trajectory(env, 5)
    env.reset(seed=123)  # something else in between
    obs2, rew2 = _trajectory(env, 5)
    assert _same(obs1, obs2) and rew1 == rew2
    env = make(name, n_agents=3, seed=0)  # a new env (the first one is closed)
    obs3, rew3 = _trajectory(env, 5)
    assert _same(obs1, obs3) and rew1 == rew3


def test_default_seed_sequence_is_reproducible(make):
    """make_env(seed=s) then reset() without seeds: the same episode sequence every time."""
    env = make("loop", n_agents=2, seed=4)
    first = [_trajectory(env, None, steps=20) for _ in range(3)]
    env = make("loop", n_agents=2, seed=4)
    again = [_trajectory(env, None, steps=20) for _ in range(3)]
    for (o1, r1), (o2, r2) in zip(first, again, strict=True):
        assert _same(o1, o2) and r1 == r2
    assert not _same(first[0][0], first[1][0])  # successive episodes differ


@pytest.mark.parametrize("name", BUILTINS)
def test_different_seeds_give_different_traffic(make, name):
    env = make(name, n_agents=2, seed=0)

    def neighbours(seed):
        episode = run_episode(env, KEEP_LANE, seed=seed, max_steps=100, record=True)
        return [np.concatenate([t[1][a]["neighbors"]["features"].ravel() for a in sorted(t[1])]) for t in episode.trace]

    a, b, again = neighbours(0), neighbours(1), neighbours(0)
    # the same seed: the very same neighbour arrays at every step
    assert len(again) == len(a) and all(np.array_equal(x, y) for x, y in zip(a, again, strict=True))
    # another seed: other traffic, not a rounding difference: at most steps the whole neighbour
    # array differs by more than 1 (metre, m/s) somewhere (every step does on the built-ins)
    steps = min(len(a), len(b))
    assert steps >= 50, steps
    differ = [x.shape != y.shape or not np.allclose(x, y, rtol=0.0, atol=1.0) for x, y in zip(a, b, strict=False)]
    assert sum(differ) >= 0.8 * steps, f"{sum(differ)} of {steps} steps differ beyond 1.0"


# ----------------------------------------------------------------- rewards and done criteria


def test_custom_reward_term(make):
    def speed_bonus(step):
        return step.ego.speed

    env = make(
        "loop",
        n_agents=2,
        seed=0,
        episode_steps=60,
        reward_terms={"speed_bonus": speed_bonus},
        reward_weights={"speed_bonus": 0.5, "progress": 0.0},
    )
    episode = run_episode(env, KEEP_LANE, record=True)
    for _, obs, rewards, *_ in episode.trace:
        for a in obs:
            assert rewards[a] == pytest.approx(0.5 * ego(obs, a, "speed"), abs=1e-4)
    assert all(r > 0 for r in episode.returns.values())
    # with progress back on, the reward is the sum of both terms
    env = make(
        "loop",
        n_agents=1,
        seed=0,
        episode_steps=60,
        reward_terms={"speed_bonus": speed_bonus},
        reward_weights={"speed_bonus": 0.5},
    )
    episode2 = run_episode(env, KEEP_LANE, record=True)
    prev = ego(episode2.reset_obs, field="route_progress")
    for _, obs, rewards, *_ in episode2.trace:
        now = ego(obs, field="route_progress")
        assert rewards["ego_0"] == pytest.approx(0.5 * ego(obs, field="speed") + (now - prev), abs=1e-4)
        prev = now


def test_reward_term_sees_the_step_context(make):
    seen = []

    def probe(step):
        seen.append((step.actions.copy(), step.active.copy(), step.dt, step.events.shape))
        return np.where(step.actions == SLOW_DOWN, -1.0, 0.0)

    env = make(
        "loop", n_agents=2, seed=0, episode_steps=10, reward_terms={"probe": probe}, reward_weights={"progress": 0.0}
    )
    episode = run_episode(env, lambda a, o, k: SLOW_DOWN if a == "ego_1" else KEEP_LANE, record=True)
    assert len(seen) == 10
    for actions, active, dt, _ in seen:
        assert actions.tolist() == [KEEP_LANE, SLOW_DOWN] and active.all() and dt == env.core.dt
    for _, _, rewards, *_ in episode.trace:
        assert rewards == {"ego_0": 0.0, "ego_1": -1.0}


def test_not_moving_terminates_an_ego_that_stops(make):
    env = make("loop", n_agents=1, seed=0, done_on={"not_moving": True}, not_moving_seconds=1.5)
    episode = run_episode(env, lambda a, o, k: KEEP_LANE if k < 30 else SLOW_DOWN, record=True)
    out = episode.outcomes["ego_0"]
    assert out.terminated and not out.truncated and "not_moving" in out.events
    speeds = [ego(t[1], field="speed") for t in episode.trace]
    assert max(speeds) > 5.0 and speeds[-1] == pytest.approx(0.0, abs=1e-6)
    stopped = next(k for k, s in enumerate(speeds) if s < 1e-6)
    steps_per_s = 1.0 / env.core.dt
    assert stopped < len(speeds) <= stopped + 1.5 * steps_per_s + 1
    # without the done criterion the same ego just waits (until the time limit)
    env = make("loop", n_agents=1, seed=0, not_moving_seconds=1.5, episode_steps=120)
    episode = run_episode(env, lambda a, o, k: KEEP_LANE if k < 30 else SLOW_DOWN, record=True)
    assert episode.outcomes["ego_0"].truncated
    assert any(t[5]["ego_0"]["events"]["not_moving"] for t in episode.trace)  # flagged, not done


# ---------------------------------------------------------------------- neighbours, waypoints


def _centres():
    """Every vehicle's box centre, heading and size, straight from libsumo."""
    out = {}
    for v in libsumo.vehicle.getIDList():
        x, y = libsumo.vehicle.getPosition(v)
        h = math.radians(90.0 - libsumo.vehicle.getAngle(v))
        length = libsumo.vehicle.getLength(v)
        out[v] = (
            x - 0.5 * length * math.cos(h),
            y - 0.5 * length * math.sin(h),
            h,
            libsumo.vehicle.getSpeed(v),
            length,
            libsumo.vehicle.getWidth(v),
        )
    return out


def test_neighbours_are_the_nearest_sorted_and_masked(make):
    k, radius = 4, 30.0
    env = make("loop", n_agents=3, seed=0, neighbors=k, neighbor_radius=radius)
    obs, _ = env.reset(seed=0)
    saw_full = saw_partial = False
    for step in range(60):
        truth = _centres()
        for a in env.agents:
            f, m = obs[a]["neighbors"]["features"], obs[a]["neighbors"]["mask"]
            ex, ey, eh = truth[a][:3]
            near = []
            for v, (x, y, h, speed, length, width) in truth.items():
                if v == a:
                    continue
                dx, dy = x - ex, y - ey
                if math.hypot(dx, dy) <= radius:
                    near.append(
                        (
                            math.hypot(dx, dy),
                            dx * math.cos(eh) + dy * math.sin(eh),
                            -dx * math.sin(eh) + dy * math.cos(eh),
                            math.remainder(h - eh, 2 * math.pi),
                            speed,
                            length,
                            width,
                        )
                    )
            near.sort()
            n = min(k, len(near))
            saw_full |= n == k
            saw_partial |= n < k
            assert m.tolist() == [1] * n + [0] * (k - n), (a, step)
            assert (f[n:] == 0).all()
            dist = np.hypot(f[:n, NEIGHBOR["rel_x"]], f[:n, NEIGHBOR["rel_y"]])
            assert (np.diff(dist) >= -1e-4).all() and (dist <= radius + 1e-4).all()
            np.testing.assert_allclose(f[:n], np.array([r[1:] for r in near[:n]]).reshape(n, 6), atol=1e-3)
        obs, *_ = env.step({a: KEEP_LANE for a in env.agents})
    assert saw_full  # the loop's traffic fills all K slots at times


def test_neighbours_beyond_the_radius_are_masked(make, straight_road):
    missions = [road_mission(lane=0, pos=20.0), road_mission(lane=1, pos=60.0)]
    env = make(straight_road(2).empty, n_agents=2, missions=missions, neighbor_radius=30.0, seed=0)
    obs, _ = env.reset()
    for a in env.possible_agents:  # the two egos are 40 m apart: out of each other's sight
        assert obs[a]["neighbors"]["mask"].sum() == 0 and (obs[a]["neighbors"]["features"] == 0).all()
    env = make(straight_road(2).empty, n_agents=2, missions=missions, neighbor_radius=50.0, seed=0)
    obs, _ = env.reset()
    f0, f1 = obs["ego_0"]["neighbors"]["features"][0], obs["ego_1"]["neighbors"]["features"][0]
    assert obs["ego_0"]["neighbors"]["mask"].tolist()[:2] == [1, 0]
    assert f0[NEIGHBOR["rel_x"]] == pytest.approx(40.0, abs=1e-3)  # ahead
    assert f0[NEIGHBOR["rel_y"]] == pytest.approx(3.2, abs=1e-3)  # one lane to the left
    assert f1[NEIGHBOR["rel_x"]] == pytest.approx(-40.0, abs=1e-3)
    assert f1[NEIGHBOR["rel_y"]] == pytest.approx(-3.2, abs=1e-3)


def test_waypoints_on_a_straight_road(make, straight_road):
    spacing, n_wp = 3.0, 6
    env = make(
        straight_road(2).empty,
        n_agents=1,
        missions=[road_mission(lane=0, speed=10.0)],
        waypoints=n_wp,
        waypoint_spacing=spacing,
        seed=0,
    )
    obs, _ = env.reset()
    for step in range(15):
        wp = obs["ego_0"]["waypoints"]
        f, m = wp["features"], wp["mask"]
        lane = int(ego(obs, field="lane_index"))
        cur, left, right = (f[WP_LANE[s]] for s in ("current", "left", "right"))
        assert m[WP_LANE["current"]].all()
        assert cur[0, WAYPOINT["rel_x"]] > 0  # the first waypoint is ahead of the ego
        np.testing.assert_allclose(np.diff(cur[:, WAYPOINT["rel_x"]]), spacing, atol=1e-3)
        np.testing.assert_allclose(cur[:, WAYPOINT["rel_y"]], -ego(obs, field="lateral_offset"), atol=0.05)
        np.testing.assert_allclose(cur[:, WAYPOINT["rel_heading"]], 0.0, atol=1e-3)
        assert (cur[:, WAYPOINT["speed_limit"]] == 20.0).all()
        assert cur[0, WAYPOINT["rel_x"]] <= spacing + 0.5 * 5.0  # within a spacing of the front
        if lane == 0:  # no lane to the right; the left one is 3.2 m to the left
            assert m[WP_LANE["right"]].sum() == 0 and (right == 0).all()
            assert m[WP_LANE["left"]].all()
            np.testing.assert_allclose(left[:, WAYPOINT["rel_y"]], 3.2, atol=0.05)
        else:
            assert m[WP_LANE["left"]].sum() == 0 and (left == 0).all()
            assert m[WP_LANE["right"]].all()
            np.testing.assert_allclose(right[:, WAYPOINT["rel_y"]], -3.2, atol=0.05)
        obs, *_ = env.step({"ego_0": KEEP_LANE if step < 5 else CHANGE_LEFT})
    assert ego(obs, field="lane_index") == 1.0


def test_waypoints_end_with_the_route(make, straight_road):
    env = make(
        straight_road(1).empty,
        n_agents=1,
        waypoints=12,
        waypoint_spacing=3.0,
        seed=0,
        missions=[road_mission(lane=0, pos=ROAD_LENGTH - 15.0, speed=0.0, goal=None)],
    )
    obs, _ = env.reset()
    m = obs["ego_0"]["waypoints"]["mask"][WP_LANE["current"]]
    ahead = int(m.sum())
    assert 0 < ahead < 12 and m.tolist() == [1] * ahead + [0] * (12 - ahead)
    assert (obs["ego_0"]["waypoints"]["features"][WP_LANE["current"], ahead:] == 0).all()


@pytest.mark.parametrize("name", BUILTINS)
def test_first_waypoint_is_just_ahead_of_the_ego(make, name):
    """Along the whole route (junctions and lane drops included) the next waypoint of the
    current lane lies ahead of the ego, within about one spacing of its front bumper and
    within a lane's half width of its heading line: it is where a keep_lane ego drives."""
    spacing = 3.0
    env = make(name, n_agents=4, seed=0, safety="on", waypoints=4, waypoint_spacing=spacing)
    half_length = 0.5 * float(env.core.built.params["ego_type"]["length"])
    episode = run_episode(env, KEEP_LANE, record=True)
    bad = []
    for k, (_, obs, _, _, _, infos) in enumerate(episode.trace):
        for a in obs:
            wp = obs[a]["waypoints"]
            if not wp["mask"][WP_LANE["current"], 0]:
                continue
            x, y = wp["features"][WP_LANE["current"], 0, [WAYPOINT["rel_x"], WAYPOINT["rel_y"]]]
            if not (0.0 < x <= half_length + spacing + 1.0 and abs(y) < 2.0):
                bad.append(
                    f"step {k + 1} {a} at route metre {infos[a]['route_progress']:.1f}: "
                    f"first waypoint at ({x:.1f}, {y:.1f}) m"
                )
    assert not bad, f"{len(bad)} bad steps, e.g.: " + "; ".join(bad[:3])


@pytest.mark.slow
@pytest.mark.parametrize("safety", ["on", "relaxed", "off"])
@pytest.mark.parametrize("name", BUILTINS)
def test_soak_many_egos_random_driving(make, name, safety):
    """16 egos under random actions, three full episodes: the contract holds throughout
    (run_episode checks it), observations stay in their space and every ego ends once."""
    env = make(name, n_agents=16, seed=1, safety=safety)
    for k in range(3):
        episode = run_episode(env, random_policy(k), record=True)
        assert set(episode.outcomes) == set(env.possible_agents)
        for _, obs, rewards, *_ in episode.trace:
            for a, o in obs.items():
                assert env.observation_space(a).contains(o)
                assert np.isfinite(rewards[a])
