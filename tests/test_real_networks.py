"""Every drivable network shipped in the eclipse-sumo wheel: real city and highway networks
(OpenStreetMap imports, city models) whose junctions are irregular, unlike the built-ins'.
4 egos on random missions, one episode under the scripted keep_lane policy and one under
SUMO's own driver. Real SUMO through libsumo."""

from __future__ import annotations

import glob
import os

import libsumo
import numpy as np
import pytest
import sumo

import marl_drive
from marl_drive.policies import make_policy
from marl_drive.scenarios import ScenarioError

TOOLS = os.path.join(sumo.SUMO_HOME, "tools")
GAME = ("fkk_in", "A10KW", "bs3d", "DRT", "highway", "cross", "grid6", "square", "ramp", "corridor", "kuehne")
NETWORKS = {name: glob.glob(os.path.join(TOOLS, "game", name, "*.net.xml*"))[0] for name in GAME}
NETWORKS.update(
    {
        f"rilsa{i}": os.path.join(
            TOOLS, "sumolib", "scenario", "scenarios", "RealWorld", f"RiLSA_example{i}", f"rilsa{i}.net.xml"
        )
        for i in (1, 2, 3, 4)
    }
)
STEPS = 300
SLACK = 0.05  # metres: route progress may run ahead of SUMO's odometer by this much in a step


def _finite(obs) -> bool:
    if isinstance(obs, dict):
        return all(_finite(v) for v in obs.values())
    return bool(np.isfinite(np.asarray(obs, float)).all())


def _lane_segments(net):
    """Every lane's centreline (junction lanes too) as segments a -> b (complex) with the
    lane's half width."""
    a, b, half = [], [], []
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            pts = [complex(x, y) for x, y, *_ in lane.getShape()]
            a += pts[:-1]
            b += pts[1:]
            half += [0.5 * lane.getWidth()] * (len(pts) - 1)
    return np.array(a), np.array(b), np.array(half)


def _off_lane(point: complex, segments, tolerance: float = 0.3) -> bool:
    a, b, half = segments
    d = b - a
    t = np.clip(((point - a) * d.conj()).real / np.maximum(np.abs(d) ** 2, 1e-12), 0.0, 1.0)
    return not (np.abs(point - (a + t * d)) <= half + tolerance).any()


def _episode(env, policy_name: str, segments) -> dict:
    """Drive one episode; returns what went wrong, by kind."""
    core = env.core
    policy = make_policy(policy_name, env)
    obs, _ = env.reset(seed=0)
    bad = {
        "ahead_of_odometer": [],
        "backwards": [],
        "wrong_way": [],
        "off_route": [],
        "waypoint_off_lane": [],
        "not_finite": [],
    }
    odometer = {a: libsumo.vehicle.getDistance(a) for a in env.agents}
    progress = core.ego.progress.copy()
    steps = 0
    while env.agents and steps < STEPS:
        obs, _, _, _, infos = env.step(policy(obs))
        steps += 1
        for a in env.agents:
            i = core.agent_ids.index(a)
            driven = libsumo.vehicle.getDistance(a) - odometer[a]
            odometer[a] += driven
            moved = core.ego.progress[i] - progress[i]
            if moved > driven + SLACK:
                bad["ahead_of_odometer"].append((steps, a, round(moved, 2), round(driven, 2)))
            if moved < -SLACK:
                bad["backwards"].append((steps, a, round(moved, 2)))
            if not _finite(obs[a]):
                bad["not_finite"].append((steps, a))
            if steps % 10 == 1:  # the next waypoints of the ego's own lane lie on a lane of the network
                wp = obs[a]["waypoints"]
                feats, mask = wp["features"][1], wp["mask"][1].astype(bool)  # the current lane's path
                for rel in feats[mask][:3]:
                    world = core.ego.z[i] + complex(float(rel[0]), float(rel[1])) * core.ego.u[i]
                    if _off_lane(world, segments):
                        bad["waypoint_off_lane"].append((steps, a, round(world.real, 1), round(world.imag, 1)))
        if policy_name == "sumo":  # SUMO drives them along their routes: never wrong way, never off it
            for a, info in infos.items():
                for event in ("wrong_way", "off_route"):
                    if info["events"][event]:
                        bad[event].append((steps, a))
        progress = core.ego.progress.copy()
    return {k: v for k, v in bad.items() if v}


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_real_networks_give_sound_progress_waypoints_and_events(name):
    """Route progress never runs ahead of the metres SUMO's odometer counts and never goes
    back; egos that SUMO drives along their routes are never wrong_way or off_route; the next
    waypoints lie on a lane; observations are finite."""
    env = marl_drive.make_env(NETWORKS[name], n_agents=4, seed=0)
    try:
        segments = _lane_segments(env.core.map.net)
        for policy in ("keep_lane", "sumo"):
            assert _episode(env, policy, segments) == {}, policy
    finally:
        env.close()


@pytest.mark.parametrize("name", ["racing", "rail"])
def test_networks_without_drivable_edges_say_so_with_a_vclass_hint(name):
    path = glob.glob(os.path.join(TOOLS, "game", name, "*.net.xml*"))[0]
    with pytest.raises(ScenarioError, match=r"no drivable edges.*ego_type=\{'vClass'"):
        marl_drive.make_env(path, n_agents=1)


def test_progress_does_not_jump_leaving_a_junction_of_uneven_connections():
    """Ingolstadt: from 30399663#1 to 28639688#1 the three junction connections are 66.0,
    42.4 and 36.1 m long. The progress of an ego on the shorter one once jumped ~31 m as it
    left the junction (reward 30.95 for 1.1 m driven)."""
    mission = marl_drive.scenarios.Mission(route=("30399663#1", "28639688#1"), start_lane=4, start_pos=30, goal_pos=15)
    env = marl_drive.make_env(NETWORKS["fkk_in"], n_agents=1, density=0.0, flow_rate=0.0, seed=0, missions=[mission])
    try:
        env.reset(seed=0)
        before, odometer, steps = env.core.ego.progress[0], libsumo.vehicle.getDistance("ego_0"), 0
        while env.agents:
            _, reward, *_ = env.step({"ego_0": 0})
            steps += 1
            if env.agents:
                now, driven = env.core.ego.progress[0], libsumo.vehicle.getDistance("ego_0") - odometer
                odometer += driven
                assert -SLACK <= now - before <= driven + SLACK
                assert reward["ego_0"] <= driven + SLACK  # the progress reward pays metres driven
                before = now
        assert steps > 50
    finally:
        env.close()


def test_no_false_wrong_way_after_a_u_turn():
    """Ingolstadt's U-turn -306431310#1 -> 306431310#1: the lane direction was taken up to a
    waypoint spacing ahead of the front bumper, so a keep_lane ego was flagged wrong_way
    (and, with done_on wrong_way, terminated) as it came out of the turn."""
    mission = marl_drive.scenarios.Mission(
        route=("-306431310#1", "306431310#1"), start_lane=1, start_pos=10, goal_pos=20
    )
    env = marl_drive.make_env(
        NETWORKS["fkk_in"],
        n_agents=1,
        density=0.0,
        flow_rate=0.0,
        seed=0,
        missions=[mission],
        done_on={"wrong_way": True},
    )
    try:
        env.reset(seed=0)
        while env.agents:
            _, _, term, _, infos = env.step({"ego_0": 0})
            assert not infos["ego_0"]["events"]["wrong_way"]
        assert infos["ego_0"]["events"]["reached_goal"]
    finally:
        env.close()
