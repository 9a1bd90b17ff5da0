"""The `junction_foes` observation: the vehicles whose path through the next junction
conflicts with the ego's, read from SUMO. Real SUMO through libsumo; the reference is
libsumo's own getJunctionFoes for the same vehicle."""

from __future__ import annotations

import os

import libsumo
import numpy as np
import pytest
import sumo
import torch

import marl_drive
from conftest import observations_in_sumo
from marl_drive.constants import JUNCTION_FOE_FIELDS
from marl_drive.envs import make_torchrl_env
from marl_drive.policies import make_policy

K, RANGE = 3, 40.0
EGO_D, FOE_D, EGO_EXIT, FOE_EXIT, FOE_SPEED, EGO_YIELDS, FOE_YIELDS = range(len(JUNCTION_FOE_FIELDS))
RILSA = os.path.join(
    sumo.SUMO_HOME, "tools", "sumolib", "scenario", "scenarios", "RealWorld", "RiLSA_example1", "rilsa1.net.xml"
)


def _path_through(internal: str) -> list[str]:
    """Internal `internal` and the internal lanes that follow it (a split turn has several)."""
    path = [internal]
    while (links := libsumo.lane.getLinks(path[-1])) and links[0][4].startswith(":"):
        path.append(links[0][4])
    return path


def _inside(vid: str) -> dict[str, tuple]:
    """The vehicles on internal lanes crossing `vid`'s path through the junction it is in or
    enters next, measured to the start of those lanes (the documented rule for foes already
    inside a junction)."""
    lane, pos = libsumo.vehicle.getLaneID(vid), libsumo.vehicle.getLanePosition(vid)
    if lane.startswith(":"):
        path, ego_d = _path_through(lane), -pos
    else:
        links = libsumo.vehicle.getNextLinks(vid)
        ego_d = libsumo.lane.getLength(lane) - pos
        if ego_d > RANGE or not links or not links[0][4].startswith(":"):
            return {}
        path = _path_through(links[0][4])
    ego_exit = ego_d + sum(libsumo.lane.getLength(p) for p in path)
    rows = {}
    for foe_lane in {f for p in path for f in libsumo.lane.getInternalFoes(p)}:
        for foe in libsumo.lane.getLastStepVehicleIDs(foe_lane):
            foe_pos = libsumo.vehicle.getLanePosition(foe)
            rows[foe] = (ego_d, -foe_pos, ego_exit, libsumo.lane.getLength(foe_lane) - foe_pos, 1.0, 0.0)
    rows.pop(vid, None)
    return rows


def _nearest_per_foe(vid: str) -> tuple[dict[str, tuple], set[str]]:
    """libsumo's conflicts of `vid` that neither vehicle has cleared, and the vehicles inside
    the junction on crossing lanes that libsumo did not report: the nearest one per foe; and
    the foes that came from the second source."""
    best: dict[str, tuple] = {}
    approaching = libsumo.vehicle.getJunctionFoes(vid, RANGE)
    for foe, ego_d, foe_d, ego_exit, foe_exit, _el, _fl, ego_yields, foe_yields in approaching:
        if ego_exit > 0 and foe_exit > 0 and foe_d >= -RANGE and (foe not in best or ego_d < best[foe][0]):
            best[foe] = (ego_d, foe_d, ego_exit, foe_exit, float(ego_yields), float(foe_yields))
    reported = {row[0] for row in approaching}
    inside = {foe: row for foe, row in _inside(vid).items() if foe not in reported}
    best.update(inside)
    return {foe: (*row[:4], libsumo.vehicle.getSpeed(foe), *row[4:]) for foe, row in best.items()}, set(inside)


def _drive_and_compare(env, policy, steps: int) -> dict[str, int]:
    """Step `env` under `policy`; after every step each live ego's `junction_foes` must hold
    the K nearest of libsumo's conflicts for it, nearest first, zero rows past the mask.
    Returns counts of what was seen."""
    seen = {"rows": 0, "ego_yields": 0, "foe_yields": 0, "ego_first": 0, "inside": 0}
    for agent, o in observations_in_sumo(env, policy, steps):
        f, m = o["junction_foes"]["features"], o["junction_foes"]["mask"]
        assert env.observation_space(agent)["junction_foes"].contains(o["junction_foes"])
        conflicts, inside = _nearest_per_foe(agent)
        want = sorted(conflicts.values())[:K]
        assert m.tolist() == [1] * len(want) + [0] * (K - len(want)), agent
        np.testing.assert_allclose(f[: len(want)], np.array(want, np.float32).reshape(-1, f.shape[1]), atol=1e-3)
        assert not f[len(want) :].any()
        assert (np.diff(f[m == 1, EGO_D]) >= 0).all()  # nearest conflict first
        seen["rows"] += len(want)
        seen["ego_yields"] += int(f[m == 1, EGO_YIELDS].sum())
        seen["foe_yields"] += int(f[m == 1, FOE_YIELDS].sum())
        seen["ego_first"] += int(((f[:, EGO_YIELDS] == 0) & (m == 1)).sum())
        nearest_k = sorted(conflicts, key=lambda foe: conflicts[foe][:2])[:K]
        seen["inside"] += len(inside & set(nearest_k))  # shown foes already in the junction
    return seen


def test_junction_foes_on_the_unsignalised_intersection(make):
    env = make(
        "intersection_unsignalised",
        n_agents=4,
        seed=0,
        observations=("ego", "junction_foes"),
        junction_foes=K,
        junction_range=RANGE,
    )
    seen = _drive_and_compare(env, make_policy("sumo", env), steps=250)
    # egos meet the crossing traffic, before and inside the junction; SUMO's right of way
    # makes some yield and some not
    assert seen["rows"] > 100 and seen["ego_yields"] > 0 and seen["ego_first"] > 0 and seen["inside"] > 0, seen


def test_junction_foes_on_a_real_network(make):
    """RiLSA example 1: a real junction layout shipped with SUMO, with turning lanes."""
    env = make(RILSA, n_agents=4, seed=3, observations=("ego", "junction_foes"), junction_foes=K, junction_range=RANGE)
    seen = _drive_and_compare(env, make_policy("sumo", env), steps=200)
    assert seen["rows"] > 0, seen


def test_junction_foes_of_egos_that_leave_the_road(make):
    """Bicycle-model egos steered off the road stand on no lane: they observe no foes there,
    and the step goes on (their off_road event ends them)."""
    env = make("intersection", n_agents=4, seed=0, action="continuous", observations=("ego", "junction_foes"))
    obs, _ = env.reset(seed=0)
    ended = set()
    for _ in range(80):
        obs, _, terminated, truncated, infos = env.step({a: np.array([0.6, 0.0, 0.5], np.float32) for a in env.agents})
        ended |= {a for a in infos if infos[a]["events"]["off_road"]}
        if not env.agents:
            break
    assert ended  # the steering took egos off the road, and reading their foes did not fail


def test_no_junction_no_foes(make):
    env = make("loop", n_agents=2, seed=0, observations=("junction_foes",))
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        assert all(not o["junction_foes"]["mask"].any() for o in obs.values())
        obs, *_ = env.step({a: 0 for a in env.agents})


@pytest.mark.parametrize("key, value", [("junction_foes", 0), ("junction_range", -1.0)])
def test_junction_foe_settings_are_validated(key, value):
    with pytest.raises(ValueError, match=key):
        marl_drive.make_env("intersection", n_agents=1, observations=("junction_foes",), **{key: value})


def test_junction_foes_in_every_scene_of_a_batched_env():
    """Two scenes in one simulation: each scene's egos meet the traffic of their own junction."""
    env = make_torchrl_env("intersection", n_agents=2, num_envs=2, seed=0, observations=("ego", "junction_foes"))
    try:
        td = env.reset()
        assert td["agents", "observation", "junction_foes", "features"].shape == (2, 2, 4, len(JUNCTION_FOE_FIELDS))
        seen = torch.zeros(2, 2)
        for _ in range(40):
            td["agents", "action"] = torch.zeros(2, 2, dtype=torch.int64)
            td = env.step(td)["next"]
            foes = td["agents", "observation", "junction_foes"]
            seen += foes["mask"].sum(-1)
            near = foes["features"][..., EGO_D][foes["mask"].bool()]
            assert (near <= 50.0).all()  # within the default junction_range
        assert (seen > 0).all()  # every ego of both scenes approaches its junction
    finally:
        env.close()
