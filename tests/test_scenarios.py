"""Scenarios: built-ins and custom networks build, missions are valid, SUMO loads them.

Real netconvert, sumolib and libsumo; no mocks. The cache lives in a temporary folder, so
every network is built once per test session.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import xml.etree.ElementTree as ET
from itertools import pairwise
from pathlib import Path

import pytest
import sumolib

from marl_drive import scenarios
from marl_drive.scenarios import EGO_TYPE, Mission, ScenarioError
from marl_drive.scenarios import cache as cache_module
from marl_drive.scenarios.cache import sumo_binary

BUILTINS = ["intersection", "intersection_unsignalised", "loop", "merge", "roundabout"]


@pytest.fixture(scope="session", autouse=True)
def cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("marl_drive_cache")
        mp.setenv("MARL_DRIVE_CACHE", str(path))
        yield path


@pytest.fixture(scope="session")
def grid_net(tmp_path_factory) -> Path:
    """A 4x4 two-lane grid made by netgenerate."""
    path = tmp_path_factory.mktemp("grid") / "grid.net.xml"
    subprocess.run(
        [
            sumo_binary("netgenerate"),
            "--grid",
            "--grid.number",
            "4",
            "--grid.length",
            "120",
            "--default.lanenumber",
            "2",
            "--no-turnarounds",
            "true",
            "-o",
            str(path),
        ],
        check=True,
        capture_output=True,
    )
    return path


def assert_missions_valid(built: scenarios.BuiltScenario, n_agents: int) -> None:
    net = sumolib.net.readNet(str(built.net_file))
    assert len(built.missions) == n_agents
    for m in built.missions:
        edges = [net.getEdge(e) for e in m.route]  # raises on an unknown edge
        assert not any(e.getID().startswith(":") for e in edges)
        for a, b in pairwise(edges):
            assert b in a.getOutgoing(), f"{a.getID()} -> {b.getID()} not connected"
        assert 0 <= m.start_lane < edges[0].getLaneNumber()
        assert edges[0].getLane(m.start_lane).allows("passenger")
        assert 0 <= m.start_pos <= edges[0].getLength()
        assert m.goal_pos is None or 0 <= m.goal_pos <= edges[-1].getLength()
    for i, a in enumerate(built.missions):
        for b in built.missions[:i]:
            if (a.route[0], a.start_lane) == (b.route[0], b.start_lane):
                assert abs(a.start_pos - b.start_pos) >= 8.0, (a, b)


def assert_departures_after_first_step(built: scenarios.BuiltScenario) -> None:
    for path in built.route_files:
        for el in ET.parse(path).getroot():
            if el.tag in ("vehicle", "trip"):
                assert float(el.get("depart")) >= built.step_length
            if el.tag == "flow":
                assert float(el.get("begin")) >= built.step_length


def simulate(built: scenarios.BuiltScenario, steps: int = 50) -> tuple[list[str], int]:
    """Load in libsumo, add the egos as the core does, step; (egos present after step 1,
    background vehicles seen)."""
    import libsumo

    libsumo.start(
        [
            sumo_binary("sumo"),
            "-n",
            str(built.net_file),
            "-r",
            ",".join(map(str, built.route_files)),
            "--step-length",
            str(built.step_length),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--seed",
            "7",
            *built.sumo_args,
        ]
    )
    try:
        for i, m in enumerate(built.missions):
            libsumo.route.add(f"ego_route_{i}", list(m.route))
            libsumo.vehicle.add(
                f"ego_{i}",
                f"ego_route_{i}",
                typeID=EGO_TYPE,
                depart="now",
                departLane=str(m.start_lane),
                departPos=str(m.start_pos),
                departSpeed=str(m.start_speed),
            )
        libsumo.simulationStep()
        present = [v for v in libsumo.vehicle.getIDList() if v.startswith("ego_")]
        background = set()
        for _ in range(steps):
            libsumo.simulationStep()
            background.update(v for v in libsumo.vehicle.getIDList() if not v.startswith("ego_"))
        return present, len(background)
    finally:
        libsumo.close()


def test_names_info_and_params():
    assert scenarios.names() == BUILTINS
    for name in BUILTINS:
        info = scenarios.info(name)
        assert info.name == name and info.description
        params = scenarios.scenario_params(name)
        for key in (
            "density",
            "flow_rate",
            "vehicle_types",
            "ego_type",
            "missions",
            "episode_steps",
            "step_length",
            "action_repeat",
        ):
            assert key in params
        params["vehicle_types"].clear()  # a copy: the defaults stay intact
        assert scenarios.scenario_params(name)["vehicle_types"]
    assert scenarios.scenario_params("loop")["flow_rate"] == 0


@pytest.mark.parametrize("n_agents", [1, 32])
@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_builds_valid_missions(name, n_agents):
    built = scenarios.build(name, n_agents)
    assert built.net_file.is_file() and all(p.is_file() for p in built.route_files)
    assert built.step_length == 0.1 and built.episode_steps == built.params["episode_steps"]
    assert_missions_valid(built, n_agents)
    assert_departures_after_first_step(built)
    if name == "loop":
        assert all(m.goal_pos is None for m in built.missions)
        ring_length = sum(
            sumolib.net.readNet(str(built.net_file)).getEdge(e).getLength() for e in built.missions[0].route
        )
        assert ring_length >= built.episode_steps * built.step_length * built.params["speed_limit"]
    else:
        assert all(m.goal_pos is not None for m in built.missions)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_in_sumo(name):
    built = scenarios.build(name, 32)
    present, background = simulate(built)
    assert sorted(present) == sorted(f"ego_{i}" for i in range(32))
    assert background > 0


def test_network_features():
    roundabout = sumolib.net.readNet(str(scenarios.build("roundabout", 1).net_file))
    assert roundabout.getRoundabouts()
    merge = sumolib.net.readNet(str(scenarios.build("merge", 1).net_file))
    assert merge.getNode("zipper").getType() == "zipper"
    tls = sumolib.net.readNet(str(scenarios.build("intersection", 1).net_file))
    assert tls.getNode("centre").getType() == "traffic_light"
    plain = sumolib.net.readNet(str(scenarios.build("intersection_unsignalised", 1).net_file))
    assert plain.getNode("centre").getType() == "priority"


def test_cache_is_reused_and_keyed_by_network_params(cache):
    first = scenarios.build("loop", 2, radius=90.0)
    runs, mtime = cache_module.netconvert_runs, first.net_file.stat().st_mtime_ns
    again = scenarios.build("loop", 2, radius=90.0)
    assert again.net_file == first.net_file and again.route_files == first.route_files
    assert cache_module.netconvert_runs == runs and first.net_file.stat().st_mtime_ns == mtime
    denser = scenarios.build("loop", 2, radius=90.0, density=30.0)  # same roads, more traffic
    assert denser.net_file == first.net_file and denser.route_files != first.route_files
    assert cache_module.netconvert_runs == runs
    wider = scenarios.build("loop", 2, radius=90.0, lanes=2)
    assert wider.net_file != first.net_file and cache_module.netconvert_runs == runs + 1


def test_parameters_are_applied():
    built = scenarios.build(
        "loop", 1, lanes=2, step_length=0.05, action_repeat=2, ego_type={"accel": 4.0}, episode_steps=50
    )
    net = sumolib.net.readNet(str(built.net_file))
    assert net.getEdge("ring_0").getLaneNumber() == 2
    assert (built.step_length, built.action_repeat, built.episode_steps) == (0.05, 2, 50)
    ego = [el for el in ET.parse(built.route_files[0]).getroot() if el.get("id") == EGO_TYPE][0]
    assert ego.get("accel") == "4" and ego.get("length") == "5"  # merged over the defaults
    assert_departures_after_first_step(built)


def test_netconvert_failure_is_reported_and_cleaned_up(cache):
    with pytest.raises(ScenarioError, match="netconvert failed(.|\n)*Missing position"):
        cache_module.build_net("broken", {"nodes": "<nodes><node id='a' x='0'/></nodes>", "edges": "<edges/>"})
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no temp folders left


def _build_roundabout_net(_) -> str:
    return str(scenarios.build("roundabout", 1, radius=27.0).net_file)


def test_parallel_builds_race_safely(tmp_path, monkeypatch):
    monkeypatch.setenv("MARL_DRIVE_CACHE", str(tmp_path))
    with multiprocessing.get_context("fork").Pool(4) as pool:
        paths = pool.map(_build_roundabout_net, range(4))
    assert len(set(paths)) == 1 and Path(paths[0]).is_file()
    assert [p.name for p in tmp_path.iterdir()] == [Path(paths[0]).parent.name]


def test_user_missions_are_used_as_given():
    mission = Mission(route=("ramp", "accel", "main_out"), start_lane=0, start_pos=50.0, goal_pos=100.0)
    as_dict = {"route": ["main_in", "accel", "main_out"], "start_lane": 1, "start_pos": 30.0}
    built = scenarios.build("merge", 2, missions=[mission, as_dict])
    assert built.missions[0] == mission
    assert built.missions[1] == Mission(("main_in", "accel", "main_out"), 1, 30.0)


def _bad_net(tmp_path: Path) -> Path:
    path = tmp_path / "broken.net.xml"
    path.write_text("<net><edge id='a' <<< not xml")
    return path


def _walkway_net(tmp_path: Path) -> Path:
    path = tmp_path / "walk.net.xml"
    subprocess.run(
        [sumo_binary("netgenerate"), "--grid", "--grid.number", "2", "--default.allow", "pedestrian", "-o", str(path)],
        check=True,
        capture_output=True,
    )
    return path


MERGE_ROUTE = ["ramp", "accel", "main_out"]
ERRORS = [
    (lambda tmp: scenarios.build("looop", 1), ["unknown scenario", "'looop'", "loop", "roundabout", ".net.xml"]),
    (lambda tmp: scenarios.info("nope"), ["unknown scenario", "merge"]),
    (lambda tmp: scenarios.build(tmp / "missing.net.xml", 1), ["does not exist", "missing.net.xml"]),
    (lambda tmp: scenarios.build(tmp / "map.osm", 1), ["extension", ".net.xml", ".sumocfg"]),
    (lambda tmp: scenarios.scenario_params("map.txt"), ["extension"]),
    (lambda tmp: scenarios.build(_bad_net(tmp), 1), ["cannot read", "broken.net.xml"]),
    (lambda tmp: scenarios.build(_walkway_net(tmp), 1), ["no drivable edges", "passenger"]),
    (lambda tmp: scenarios.build("loop", 1, lanse=2), ["unknown parameter", "'lanse'", "lanes", "radius"]),
    (lambda tmp: scenarios.build("loop", 1, lanes="3"), ["'lanes'", "must be an int", "'3'"]),
    (lambda tmp: scenarios.build("loop", 1, density="high"), ["'density'", "must be a number"]),
    (lambda tmp: scenarios.build("loop", 1, missions="ramp"), ["'missions'", "list"]),
    (lambda tmp: scenarios.build("loop", 1, lanes=0), ["'lanes'", "between 1 and 6", "0"]),
    (lambda tmp: scenarios.build("loop", 0), ["n_agents", "1 to 32", "0"]),
    (lambda tmp: scenarios.build("loop", 33), ["n_agents", "1 to 32", "33"]),
    (
        lambda tmp: scenarios.build("merge", 1, missions=[{"route": ["ramp", "nope"]}]),
        ["unknown edge", "'nope'", "main_out"],
    ),
    (
        lambda tmp: scenarios.build("merge", 2, missions=[{"route": MERGE_ROUTE, "start_pos": 50.0}]),
        ["1 mission", "n_agents=2"],
    ),
    (
        lambda tmp: scenarios.build("merge", 1, missions=[{"route": ["main_out", "ramp"]}]),
        ["not connected", "'main_out'", "'ramp'"],
    ),
    (
        lambda tmp: scenarios.build("merge", 1, missions=[{"route": MERGE_ROUTE, "start_lane": 3}]),
        ["start_lane 3", "valid lanes"],
    ),
    (
        lambda tmp: scenarios.build("merge", 1, missions=[{"route": MERGE_ROUTE, "speed": 3}]),
        ["unknown key", "speed", "start_speed"],
    ),
    (
        lambda tmp: scenarios.build("merge", 2, missions=[{"route": MERGE_ROUTE, "start_pos": 50.0}] * 2),
        ["apart", "'ramp'"],
    ),
    (
        lambda tmp: scenarios.build("intersection_unsignalised", 1, junction_type="stop"),
        ["'junction_type'", "right_before_left", "'stop'"],
    ),
    (lambda tmp: scenarios.build("intersection", 32, arm_length=60.0), ["no room", "fewer agents"]),
]


@pytest.mark.parametrize("call,words", ERRORS, ids=[" ".join(w[:2]) for _, w in ERRORS])
def test_errors_name_the_problem(tmp_path, call, words):
    (tmp_path / "map.osm").write_text("<osm/>")
    with pytest.raises(ScenarioError) as err:
        call(tmp_path)
    for word in words:
        assert word in str(err.value), f"{word!r} not in: {err.value}"


def test_custom_net_random_missions(grid_net):
    built = scenarios.build(grid_net, 32, seed=3)
    assert_missions_valid(built, 32)
    assert_departures_after_first_step(built)
    net = sumolib.net.readNet(str(grid_net))
    for m in built.missions:
        assert sum(net.getEdge(e).getLength() for e in m.route) >= 200.0
    assert scenarios.build(grid_net, 32, seed=3).missions == built.missions
    assert scenarios.build(grid_net, 32, seed=4).missions != built.missions
    # the background routes do not depend on the seed (SUMO's --seed varies the traffic)
    assert scenarios.build(grid_net, 32, seed=4).route_files == built.route_files
    present, background = simulate(built)
    assert len(present) == 32 and background > 0
    with pytest.raises(ScenarioError, match="min_route_length"):
        scenarios.build(grid_net, 1, seed=0, min_route_length=1e6)


def test_custom_sumocfg_keeps_its_routes(grid_net, tmp_path):
    routes = tmp_path / "mine.rou.xml"
    routes.write_text('<routes><flow id="f" begin="1" end="100" period="2" from="A0B0" to="B0C0"/></routes>')
    cfg = tmp_path / "sim.sumocfg"
    rel_net = os.path.relpath(grid_net, tmp_path)
    cfg.write_text(
        f'<configuration><input><net-file value="{rel_net}"/>'
        '<route-files value="mine.rou.xml"/></input></configuration>'
    )
    built = scenarios.build(cfg, 4, seed=1)
    assert built.net_file == grid_net.resolve() and built.route_files[1] == routes.resolve()
    assert EGO_TYPE in built.route_files[0].read_text()
    assert_missions_valid(built, 4)
    present, background = simulate(built)
    assert len(present) == 4 and background > 0
