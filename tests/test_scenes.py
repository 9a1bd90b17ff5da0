"""Scenes: K copies of a built scenario in one SUMO network (real SUMO through libsumo).

The geometry checks compare every scene of the merged network with the source network
shifted by k * pitch: lanes (junction-internal ones included) with sumolib, and every
element and attribute of the XML (junctions, connections, traffic-light programs, ...).
"""

from __future__ import annotations

import dataclasses
import gzip
import re
import xml.etree.ElementTree as ET
from itertools import pairwise
from pathlib import Path

import libsumo
import pytest
import sumo
import sumolib

from marl_drive import scenarios
from marl_drive.scenarios import cache, scenes
from marl_drive.scenarios.scenes import replicate, scene_of
from marl_drive.scenarios.spec import EGO_TYPE

GAME = Path(sumo.SUMO_HOME) / "tools" / "game"
INGOLSTADT = GAME / "fkk_in"
TOL = 1e-2  # metres


@pytest.fixture(scope="module")
def ingolstadt(tmp_path_factory):
    """The Ingolstadt game network with its flows and its traffic-light program, as a
    .sumocfg scenario (without the game's output files)."""
    cfg = tmp_path_factory.mktemp("ingolstadt") / "fkk_in.sumocfg"
    cfg.write_text(f"""<configuration><input>
        <net-file value="{INGOLSTADT / "ingolstadt.net.xml.gz"}"/>
        <route-files value="{INGOLSTADT / "fkk_in.rou.xml"}"/>
        <additional-files value="{INGOLSTADT / "fkk_in.tls.add.xml"}"/>
    </input></configuration>""")
    return scenarios.build(cfg, 2, seed=0)


# ------------------------------------------------------------------------------- helpers


def unprefix(value: str, prefix: str) -> str | None:
    """Ids in `value` without the scene prefix; None if one lacks it (another scene's)."""
    tokens = re.split(r"(\s+|->|,)", value)
    out = []
    for t in tokens:
        if not t or re.fullmatch(r"\s+|->|,", t):
            out.append(t)
            continue
        colon = ":" if t.startswith(":") else ""
        bare = t[len(colon) :]
        if not bare.startswith(prefix):
            return None
        out.append(colon + bare[len(prefix) :])
    return "".join(out)


ID_ATTRS = {
    "id",
    "from",
    "to",
    "via",
    "tl",
    "incLanes",
    "intLanes",
    "edges",
    "nodes",
    "lane",
    "crossingEdges",
    "bidi",
    "prohibitor",
    "prohibited",
}
SHAPE_ATTRS = {"shape", "outlineShape"}


def parse(path: Path) -> ET.Element:
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rb") as f:
        return ET.parse(f).getroot()


def canonical(root: ET.Element, prefix: str, dx: float) -> dict:
    """{element key: attributes} of one scene: ids without prefix, x shifted back by dx."""
    out = {}

    def walk(el, parent_key):
        for i, child in enumerate(el):
            if child.tag in ("location", "type"):
                continue
            attrs = {}
            for name, value in child.attrib.items():
                if name in ID_ATTRS:
                    value = unprefix(value, prefix)
                    if value is None:
                        break  # another scene's element
                elif name in SHAPE_ATTRS:
                    value = [(float(p.split(",")[0]) - dx, *map(float, p.split(",")[1:])) for p in value.split()]
                elif name == "x" and child.tag == "junction":
                    value = float(value) - dx
                attrs[name] = value
            else:
                key = (
                    parent_key,
                    child.tag,
                    attrs.get("id"),
                    attrs.get("from"),
                    attrs.get("to"),
                    attrs.get("fromLane"),
                    attrs.get("toLane"),
                    attrs.get("programID"),
                    attrs.get("index"),
                    attrs.get("key"),
                    i if child.tag == "phase" else None,
                )
                assert key not in out, key
                out[key] = attrs
                walk(child, key)

    walk(root, None)
    return out


def same(a, b) -> bool:
    if isinstance(a, float):
        return isinstance(b, float) and abs(a - b) <= TOL
    if isinstance(a, list):
        return (
            isinstance(b, list)
            and len(a) == len(b)
            and all(
                len(p) == len(q) and all(abs(u - v) <= TOL for u, v in zip(p, q, strict=True))
                for p, q in zip(a, b, strict=True)
            )
        )
    return a == b


def assert_scene_is_source(source: Path, merged: Path, prefix: str, dx: float) -> int:
    """Every element and attribute of scene `prefix` equals the source's; returns the count."""
    src, scene = canonical(parse(source), "", 0.0), canonical(parse(merged), prefix, dx)
    assert src.keys() == scene.keys()
    bad = [
        (k, name, a.get(name), scene[k].get(name))
        for k, a in src.items()
        for name in set(a) | set(scene[k])
        if not same(a.get(name), scene[k].get(name))
    ]
    assert not bad, bad[:5]
    return len(src)


def assert_lanes_shifted(src: sumolib.net.Net, merged: sumolib.net.Net, prefix: str, dx: float):
    """sumolib's view: lanes (internal ones too), connections, traffic lights of the scene."""

    def pid(i):
        return ":" + prefix + i[1:] if i.startswith(":") else prefix + i

    n = 0
    for edge in src.getEdges(withInternal=True):
        copy = merged.getEdge(pid(edge.getID()))
        for lane in edge.getLanes():
            other = copy.getLane(lane.getIndex())
            assert other.getID() == pid(lane.getID())
            assert abs(other.getLength() - lane.getLength()) <= TOL
            shape = [(x - dx, y) for x, y in other.getShape()]
            assert same([tuple(p) for p in lane.getShape()], shape), lane.getID()
            n += 1
        outgoing = {to.getID(): conns for to, conns in copy.getOutgoing().items()}
        assert len(outgoing) == len(edge.getOutgoing())
        for to, conns in edge.getOutgoing().items():

            def links(cs, ids):
                return sorted(
                    (
                        c.getFromLane().getIndex(),
                        c.getToLane().getIndex(),
                        c.getDirection(),
                        c.getState(),
                        c.getTLLinkIndex(),
                        ids(c.getTLSID()),
                        ids(c.getViaLaneID()),
                    )
                    for c in cs
                )

            assert links(conns, lambda i: pid(i) if i else "") == links(outgoing[pid(to.getID())], lambda i: i)
    for tls in src.getTrafficLights():
        other = merged.getTLS(prefix + tls.getID())
        for pid_, prog in tls.getPrograms().items():
            assert [(p.state, p.duration) for p in prog.getPhases()] == [
                (p.state, p.duration) for p in other.getPrograms()[pid_].getPhases()
            ]
    return n


def scene_boxes(net: sumolib.net.Net, prefixes) -> list[list[float]]:
    boxes = [[float("inf"), float("inf"), -float("inf"), -float("inf")] for _ in prefixes]
    points = [(e.getID(), p) for e in net.getEdges(withInternal=True) for lane in e.getLanes() for p in lane.getShape()]
    points += [(n.getID(), p) for n in net.getNodes() for p in n.getShape()]
    for ident, (x, y) in points:
        b = boxes[scene_of(ident, prefixes)]
        b[:] = [min(b[0], x), min(b[1], y), max(b[2], x), max(b[3], y)]
    return boxes


def simulate(s: scenes.Scenes, steps: int = 100) -> dict[int, int]:
    """Run the merged scenario; every vehicle must stay in its own scene's x-range."""
    per_scene = {k: 0 for k in range(s.count)}
    libsumo.start(
        [
            cache.sumo_binary("sumo"),
            "-n",
            str(s.built.net_file),
            "-r",
            ",".join(map(str, s.built.route_files)),
            *s.built.sumo_args,
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
        ]
    )
    try:
        seen = set()
        for _ in range(steps):
            libsumo.simulationStep()
            for vid in libsumo.vehicle.getIDList():
                k = scene_of(vid, s.prefixes)
                x, _ = libsumo.vehicle.getPosition(vid)
                lo, hi = s.x_range(k)
                assert lo - TOL <= x <= hi + TOL, (vid, x, lo, hi)
                assert s.scene_at(x) == k
                assert scene_of(libsumo.vehicle.getRoadID(vid), s.prefixes) == k
                if vid not in seen:
                    seen.add(vid)
                    per_scene[k] += 1
        assert set(libsumo.trafficlight.getIDList()) == {t for ts in s.tls for t in ts}
        return per_scene
    finally:
        libsumo.close()


# --------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("name, count", [("loop", 4), ("merge", 2), ("intersection", 2), ("roundabout", 2)])
def test_builtin_scenes_have_the_source_geometry(name, count):
    built = scenarios.build(name, 2)
    s = replicate(built, count)
    assert s.prefixes == tuple(f"s{k}_" for k in range(count))
    src = sumolib.net.readNet(str(built.net_file), withInternal=True)
    merged = sumolib.net.readNet(str(s.built.net_file), withInternal=True)
    for k, prefix in enumerate(s.prefixes):
        assert assert_lanes_shifted(src, merged, prefix, k * s.pitch) > 0
        assert assert_scene_is_source(built.net_file, s.built.net_file, prefix, k * s.pitch) > 0
    assert len(merged.getEdges(withInternal=True)) == count * len(src.getEdges(withInternal=True))
    boxes = scene_boxes(merged, s.prefixes)
    for a, b in pairwise(boxes):
        assert b[0] - a[2] >= 300.0 - TOL
    for k, box in enumerate(boxes):
        lo, hi = s.x_range(k)
        assert lo - TOL <= box[0] and box[2] <= hi + TOL
    assert s.tls == tuple(tuple(p + t.getID() for t in src.getTrafficLights()) for p in s.prefixes)


def test_ingolstadt_scenes_have_the_source_geometry(ingolstadt):
    s = replicate(ingolstadt, 2)
    src = sumolib.net.readNet(str(ingolstadt.net_file), withInternal=True)
    merged = sumolib.net.readNet(str(s.built.net_file), withInternal=True)
    for k, prefix in enumerate(s.prefixes):
        assert assert_lanes_shifted(src, merged, prefix, k * s.pitch) == 325  # 189 internal
        assert assert_scene_is_source(ingolstadt.net_file, s.built.net_file, prefix, k * s.pitch) > 1000
    a, b = scene_boxes(merged, s.prefixes)
    assert b[0] - a[2] >= 300.0 - TOL
    assert s.tls == (("s0_335525545", "s0_gneJ21"), ("s1_335525545", "s1_gneJ21"))


def test_loop_scenes_simulate_apart():
    s = replicate(scenarios.build("loop", 2), 4)
    counts = simulate(s)
    assert all(c == 32 for c in counts.values()), counts  # 16 vehicles/km on 2 km of lanes


def test_ingolstadt_scenes_simulate_apart(ingolstadt):
    s = replicate(ingolstadt, 2)
    counts = simulate(s)
    assert min(counts.values()) > 10 and abs(counts[0] - counts[1]) <= 3, counts


def test_a_lone_scene_resets_from_its_initial_vehicles():
    s = replicate(scenarios.build("loop", 2), 3)
    assert [len(v) for v in s.initial_vehicles] == [32, 32, 32]
    assert all(d["id"].startswith("s1_") and d["route"].startswith("s1_") and d["type"] for d in s.initial_vehicles[1])
    libsumo.start(
        [
            cache.sumo_binary("sumo"),
            "-n",
            str(s.built.net_file),
            "-r",
            ",".join(map(str, s.built.route_files)),
            "--no-step-log",
            "true",
        ]
    )
    try:
        for _ in range(20):
            libsumo.simulationStep()
        for vid in libsumo.vehicle.getIDList():
            if scene_of(vid, s.prefixes) == 1:
                libsumo.vehicle.remove(vid)
        libsumo.simulationStep()
        assert not any(v.startswith("s1_") for v in libsumo.vehicle.getIDList())
        for d in s.initial_vehicles[1]:
            libsumo.vehicle.add(
                d["id"],
                d["route"],
                typeID=d["type"],
                depart="now",
                departLane=d["departLane"],
                departPos=d["departPos"],
                departSpeed=d["departSpeed"],
            )
        for _ in range(5):
            libsumo.simulationStep()
        ids = libsumo.vehicle.getIDList()
        assert [sum(scene_of(v, s.prefixes) == k for v in ids) for k in range(3)] == [32] * 3
    finally:
        libsumo.close()


def test_routes_missions_and_vtypes_per_scene():
    built = scenarios.build("merge", 3, n_social=2)
    s = replicate(built, 2)
    n = len(built.missions)
    assert len(s.built.missions) == 2 * n and len(s.built.social_missions) == 4
    for k, prefix in enumerate(s.prefixes):
        for i, m in enumerate(built.missions):
            assert s.built.missions[k * n + i] == dataclasses.replace(m, route=tuple(prefix + e for e in m.route))
        assert s.built.social_missions[2 * k].route[0] == prefix + built.social_missions[0].route[0]
    root = ET.parse(s.built.route_files[0]).getroot()
    vtypes = [el.get("id") for el in root.iter("vType")]
    assert vtypes.count(EGO_TYPE) == 1 and len(vtypes) == len(set(vtypes))
    source = ET.parse(built.route_files[0]).getroot()
    for tag in ("route", "vehicle", "flow"):
        ids = [el.get("id") for el in root.iter(tag)]
        assert sorted(ids) == sorted(p + el.get("id") for el in source.iter(tag) for p in s.prefixes)
    for el in root.iter("route"):
        k = scene_of(el.get("id"), s.prefixes)
        assert all(scene_of(e, s.prefixes) == k for e in el.get("edges").split())
    for el in root.iter("flow"):
        assert scene_of(el.get("route"), s.prefixes) == scene_of(el.get("id"), s.prefixes)


def test_one_scene_is_the_scenario_itself():
    built = scenarios.build("intersection", 2)
    s = replicate(built, 1)
    assert s.built is built and s.prefixes == ("",) and s.count == 1
    assert s.tls == (("centre",),)
    assert s.pitch == replicate(built, 2).pitch
    assert len(s.initial_vehicles[0]) == len(replicate(built, 2).initial_vehicles[1])
    assert all(not d["id"].startswith("s0_") for d in s.initial_vehicles[0])
    assert scene_of("north_in", s.prefixes) == 0


def test_a_second_replicate_reuses_the_cached_network():
    built = scenarios.build("loop", 1)
    runs, builds = cache.netconvert_runs, scenes.net_builds
    first = replicate(built, 3, gap=123.0)
    assert scenes.net_builds == builds + 1
    again = replicate(built, 3, gap=123.0)
    assert again == first
    assert scenes.net_builds == builds + 1 and cache.netconvert_runs == runs


def test_inline_routes_get_ids(tmp_path):
    built = scenarios.build("loop", 1)
    rou = tmp_path / "inline.rou.xml"
    rou.write_text("""<routes>
        <vType id="car" length="5"/>
        <route id="r" edges="ring_0 ring_1"/>
        <vehicle id="a" type="car" depart="0.1" route="r" departPos="20"/>
        <vehicle id="b" type="car" depart="0.1"><route edges="ring_2 ring_3"/></vehicle>
        <trip id="t" type="car" depart="0.5" from="ring_1" to="ring_3"/>
    </routes>""")
    custom = dataclasses.replace(built, route_files=(*built.route_files, rou))
    one = replicate(custom, 1)
    assert one.built.route_files[0] == built.route_files[0]
    assert one.initial_vehicles[0][-1]["route"] == "b__route"
    assert one.initial_vehicles[0][-2] == {
        "id": "a",
        "route": "r",
        "type": "car",
        "departLane": "first",
        "departPos": "20",
        "departSpeed": "0",
        "depart": "0.1",
        "stops": [],
    }
    two = replicate(custom, 2)
    assert [d["id"] for d in two.initial_vehicles[1][-2:]] == ["s1_a", "s1_b"]
    root = ET.parse(two.built.route_files[1]).getroot()
    assert root.find("route[@id='s1_b__route']").get("edges") == "s1_ring_2 s1_ring_3"
    assert root.find("trip[@id='s1_t']").get("to") == "s1_ring_3"
    assert [el.get("id") for el in root.iter("vType")] == ["car"]


def test_what_cannot_be_replicated_says_so(tmp_path):
    built = scenarios.build("loop", 1)
    rou = tmp_path / "people.rou.xml"
    rou.write_text('<routes><person id="p" depart="0"><walk edges="ring_0"/></person></routes>')
    with pytest.raises(scenarios.ScenarioError, match=r"<person>.*num_envs=1"):
        replicate(dataclasses.replace(built, route_files=(rou,)), 2)
    add = tmp_path / "odd.add.xml"
    add.write_text('<additional><tractionSubstation id="t" voltage="600"/></additional>')
    with pytest.raises(scenarios.ScenarioError, match=r"<tractionSubstation>.*num_envs=1"):
        replicate(dataclasses.replace(built, sumo_args=("--additional-files", str(add))), 2)
    with pytest.raises(scenarios.ScenarioError, match="count"):
        replicate(built, 0)


def test_scene_of():
    prefixes = ("s0_", "s1_", "s2_")
    assert scene_of("s2_ring_0", prefixes) == 2
    assert scene_of(":s1_n0_0_0", prefixes) == 1
    assert scene_of("s10_x", tuple(f"s{k}_" for k in range(11))) == 10
    for bad in ("ring_0", "s3_ring_0", "ego_0"):
        with pytest.raises(ValueError):
            scene_of(bad, prefixes)
