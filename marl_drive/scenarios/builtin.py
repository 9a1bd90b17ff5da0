"""The built-in scenarios: road geometry as plain SUMO XML, traffic routes, mission templates.

Each builder takes resolved parameters, builds (or reuses) its network with netconvert,
and returns a `BuiltScenario`. Geometry is in metres, driving on the right; edge ids say
where a road is (`south_in` leads from the south arm into the junction).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ._xml import document, element, shape
from .cache import build_net, read_net
from .errors import ScenarioError
from .params import check_range, common_defaults
from .placement import choose_missions
from .spec import BuiltScenario, Mission, ScenarioInfo
from .traffic import BackgroundRoute, write_background

LANE_WIDTH = 3.2  # SUMO's default lane width (m)


def _arc(radius: float, a0: float, a1: float, step_deg: float = 5.0) -> list[tuple[float, float]]:
    """Points on a circle around the origin from angle a0 to a1 (radians), ends included."""
    n = max(2, math.ceil(abs(math.degrees(a1 - a0)) / step_deg))
    return [
        (radius * math.cos(a0 + (a1 - a0) * k / n), radius * math.sin(a0 + (a1 - a0) * k / n)) for k in range(n + 1)
    ]


def _node(node_id: str, x: float, y: float, node_type: str = "priority") -> str:
    return element("node", {"id": node_id, "x": x, "y": y, "type": node_type})


def _edge(edge_id: str, src: str, dst: str, lanes: int, speed: float, **extra: Any) -> str:
    return element("edge", {"id": edge_id, "from": src, "to": dst, "numLanes": lanes, "speed": speed, **extra})


def _episode_distance(p: Mapping[str, Any], speed: float) -> float:
    """Metres driven in one episode at `speed`."""
    return p["episode_steps"] * p["action_repeat"] * p["step_length"] * speed


def _finish(
    name: str,
    p: dict,
    n_agents: int,
    net_file,
    templates: Sequence[Mission],
    routes: Mapping[str, BackgroundRoute],
    entries: Mapping[str, float],
) -> BuiltScenario:
    """Place the egos, write the background route file, bundle it all."""
    net = read_net(net_file)
    missions = choose_missions(net, p, n_agents, templates)
    route_file = write_background(net_file.parent, net, p, routes, entries)
    return BuiltScenario(
        name=name,
        net_file=net_file,
        route_files=(route_file,),
        missions=missions,
        step_length=p["step_length"],
        episode_steps=p["episode_steps"],
        action_repeat=p["action_repeat"],
        params=p,
    )


# ---------------------------------------------------------------------------------- loop

LOOP_EDGES = 4


def _loop(p: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    check_range("loop", p, "lanes", 1, 6)
    check_range("loop", p, "radius", 30.0, 2000.0)
    check_range("loop", p, "speed_limit", 1.0, 70.0)
    r = p["radius"]
    angle = [2 * math.pi * i / LOOP_EDGES for i in range(LOOP_EDGES + 1)]
    nodes = [_node(f"n{i}", r * math.cos(angle[i]), r * math.sin(angle[i])) for i in range(LOOP_EDGES)]
    ring = [f"ring_{i}" for i in range(LOOP_EDGES)]
    edges = [
        _edge(
            ring[i],
            f"n{i}",
            f"n{(i + 1) % LOOP_EDGES}",
            p["lanes"],
            p["speed_limit"],
            shape=shape(_arc(r, angle[i], angle[i + 1])),
        )
        for i in range(LOOP_EDGES)
    ]
    net_file = build_net("loop", {"nodes": document("nodes", nodes), "edges": document("edges", edges)})
    net = read_net(net_file)
    ring_length = sum(net.getEdge(e).getLength() for e in ring)

    def laps(speed: float) -> int:
        return math.ceil(_episode_distance(p, speed) / ring_length) + 1

    def rotated(i: int) -> tuple[str, ...]:
        return tuple(ring[(i + k) % LOOP_EDGES] for k in range(LOOP_EDGES))

    # egos: endless missions, one template per ring edge, the ring listed for enough laps
    templates = [
        Mission(
            route=rotated(i) * laps(p["speed_limit"]),
            start_lane=i % p["lanes"],
            start_pos=net.getEdge(ring[i]).getLength() - 10.0,
            goal_pos=None,
        )
        for i in range(LOOP_EDGES)
    ]
    # background: looping routes from each ring edge (fast drivers get 1.5x the distance)
    repeat = laps(1.5 * p["speed_limit"])
    routes = {f"loop_from_{i}": BackgroundRoute(rotated(i), repeat) for i in range(LOOP_EDGES)}
    entries = {rid: p["flow_rate"] for rid in routes}
    return _finish("loop", p, n_agents, net_file, templates, routes, entries)


LOOP_DEFAULTS = {
    **common_defaults(density=16.0, flow_rate=0.0, episode_steps=1000),  # 32 vehicles
    "lanes": 3,  # lanes of the ring road
    "radius": 100.0,  # ring radius (m); ~628 m around
    "speed_limit": 20.0,  # m/s
}


# -------------------------------------------------------------------------- intersection

ARMS = {"east": (1, 0), "north": (0, 1), "west": (-1, 0), "south": (0, -1)}  # outward unit vectors
JUNCTION_TYPES = ("priority", "right_before_left", "allway_stop")


def _exit_of(arm: str, move: str) -> str:
    """The arm a vehicle coming from `arm` leaves by, turning `move` (straight/left/right)."""
    dx, dy = ARMS[arm]
    tx, ty = -dx, -dy  # direction of travel towards the centre
    out = {"straight": (tx, ty), "right": (ty, -tx), "left": (-ty, tx)}[move]
    return next(a for a, v in ARMS.items() if v == out)


# Mission templates (approach, movement), ordered so that egos spread over approaches first.
CROSSING_TEMPLATES = [
    ("south", "straight"),
    ("west", "left"),
    ("north", "straight"),
    ("east", "left"),
    ("south", "right"),
    ("west", "straight"),
    ("north", "left"),
    ("east", "right"),
]


def _crossing(name: str, p: dict, n_agents: int, junction_type: str) -> BuiltScenario:
    check_range(name, p, "lanes", 1, 4)
    check_range(name, p, "arm_length", 60.0, 5000.0)
    check_range(name, p, "speed_limit", 1.0, 40.0)
    length = p["arm_length"]
    nodes = [_node("centre", 0.0, 0.0, junction_type)]
    nodes += [_node(arm, dx * length, dy * length) for arm, (dx, dy) in ARMS.items()]
    edges = []
    for arm, (dx, _) in ARMS.items():
        road = (p["lanes"], p["speed_limit"])
        rank = 2 if dx == 0 else 1  # north-south is the main road when unsignalised
        edges.append(_edge(f"{arm}_in", arm, "centre", *road, priority=rank))
        edges.append(_edge(f"{arm}_out", "centre", arm, *road, priority=rank))
    net_file = build_net(name, {"nodes": document("nodes", nodes), "edges": document("edges", edges)})
    net = read_net(net_file)
    templates = []
    for arm, move in CROSSING_TEMPLATES:
        start, goal = net.getEdge(f"{arm}_in"), net.getEdge(f"{_exit_of(arm, move)}_out")
        templates.append(
            Mission(
                route=(start.getID(), goal.getID()),
                start_lane=p["lanes"] - 1 if move == "left" else 0,
                start_pos=start.getLength() - 40.0,
                goal_pos=min(40.0, goal.getLength() - 1.0),
            )
        )
    routes = {
        f"{arm}_{move}": BackgroundRoute((f"{arm}_in", f"{_exit_of(arm, move)}_out"))
        for arm in ARMS
        for move in ("straight", "left", "right")
    }
    entries = {rid: p["flow_rate"] for rid in routes}
    routes.update({f"{arm}_leaving": BackgroundRoute((f"{arm}_out",)) for arm in ARMS})
    return _finish(name, p, n_agents, net_file, templates, routes, entries)


def _intersection(p: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    return _crossing("intersection", p, n_agents, "traffic_light")


def _intersection_unsignalised(p: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    if p["junction_type"] not in JUNCTION_TYPES:
        raise ScenarioError(
            f"parameter 'junction_type' of scenario 'intersection_unsignalised' "
            f"must be one of {', '.join(JUNCTION_TYPES)}, "
            f"got {p['junction_type']!r}"
        )
    return _crossing("intersection_unsignalised", p, n_agents, p["junction_type"])


INTERSECTION_DEFAULTS = {
    **common_defaults(density=8.0, flow_rate=100.0, episode_steps=600),
    "lanes": 2,  # lanes per direction on every arm
    "arm_length": 200.0,  # centre of the junction to the end of each arm (m)
    "speed_limit": 13.89,  # m/s (50 km/h)
}
UNSIGNALISED_DEFAULTS = {
    **INTERSECTION_DEFAULTS,
    # SUMO node type of the centre: priority (north-south has right of way),
    # right_before_left or allway_stop
    "junction_type": "priority",
}


# ----------------------------------------------------------------------------- roundabout

RING_ORDER = ["east", "north", "west", "south"]  # counter-clockwise: driving on the right
TURNS = {"right": 1, "straight": 2, "left": 3}  # ring edges driven for each exit
ROUNDABOUT_TEMPLATES = [
    (arm, move) for move in ("straight", "left", "right") for arm in ("south", "east", "north", "west")
]


def _roundabout(p: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    check_range("roundabout", p, "lanes", 1, 3)
    check_range("roundabout", p, "radius", 12.0, 200.0)
    check_range("roundabout", p, "arm_length", 60.0, 5000.0)
    check_range("roundabout", p, "speed_limit", 1.0, 40.0)
    check_range("roundabout", p, "ring_speed_limit", 1.0, 40.0)
    r, outer = p["radius"], p["radius"] + p["arm_length"]
    angle = {arm: math.radians(90 * i) for i, arm in enumerate(RING_ORDER)}
    nodes, edges, ring = [], [], {}
    for i, arm in enumerate(RING_ORDER):
        a, nxt = angle[arm], RING_ORDER[(i + 1) % 4]
        nodes.append(_node(f"ring_{arm}", r * math.cos(a), r * math.sin(a)))
        nodes.append(_node(arm, outer * math.cos(a), outer * math.sin(a)))
        ring[arm] = f"ring_{arm}_{nxt}"
        edges.append(
            _edge(
                ring[arm],
                f"ring_{arm}",
                f"ring_{nxt}",
                p["lanes"],
                p["ring_speed_limit"],
                priority=2,
                shape=shape(_arc(r, a, a + math.pi / 2)),
            )
        )
        arm_road = (p["lanes"], p["speed_limit"])
        edges.append(_edge(f"{arm}_in", arm, f"ring_{arm}", *arm_road, priority=1))
        edges.append(_edge(f"{arm}_out", f"ring_{arm}", arm, *arm_road, priority=1))
    edges.append(
        element(
            "roundabout",
            {"nodes": " ".join(f"ring_{a}" for a in RING_ORDER), "edges": " ".join(ring[a] for a in RING_ORDER)},
        )
    )
    net_file = build_net("roundabout", {"nodes": document("nodes", nodes), "edges": document("edges", edges)})
    net = read_net(net_file)

    def path(arm: str, move: str) -> tuple[str, ...]:
        i = RING_ORDER.index(arm)
        laps = [ring[RING_ORDER[(i + k) % 4]] for k in range(TURNS[move])]
        return (f"{arm}_in", *laps, f"{RING_ORDER[(i + TURNS[move]) % 4]}_out")

    templates = []
    for arm, move in ROUNDABOUT_TEMPLATES:
        route = path(arm, move)
        start, goal = net.getEdge(route[0]), net.getEdge(route[-1])
        templates.append(
            Mission(
                route=route,
                start_lane=p["lanes"] - 1 if move == "left" else 0,
                start_pos=start.getLength() - 30.0,
                goal_pos=min(30.0, goal.getLength() - 1.0),
            )
        )
    routes = {f"{arm}_{move}": BackgroundRoute(path(arm, move)) for arm in RING_ORDER for move in TURNS}
    entries = {rid: p["flow_rate"] for rid in routes}
    for i, arm in enumerate(RING_ORDER):  # vehicles already on the ring leave at the next arm
        routes[f"ring_{arm}"] = BackgroundRoute((ring[arm], f"{RING_ORDER[(i + 1) % 4]}_out"))
        routes[f"{arm}_leaving"] = BackgroundRoute((f"{arm}_out",))
    return _finish("roundabout", p, n_agents, net_file, templates, routes, entries)


ROUNDABOUT_DEFAULTS = {
    **common_defaults(density=8.0, flow_rate=80.0, episode_steps=600),
    "lanes": 1,  # lanes on the ring and on each arm (per direction)
    "radius": 30.0,  # ring radius (m)
    "arm_length": 150.0,  # ring to the end of each arm (m)
    "speed_limit": 13.89,  # on the arms, m/s
    "ring_speed_limit": 8.0,  # on the ring, m/s
}


# ---------------------------------------------------------------------------------- merge


def _merge(p: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    check_range("merge", p, "lanes", 1, 4)
    check_range("merge", p, "speed_limit", 1.0, 70.0)
    check_range("merge", p, "ramp_speed_limit", 1.0, 70.0)
    check_range("merge", p, "ramp_flow_rate", 0.0, 20000.0)
    for name in ("upstream_length", "ramp_length", "accel_length", "downstream_length"):
        check_range("merge", p, name, 50.0, 10000.0)
    lanes, acc = p["lanes"], p["accel_length"]
    # main road along y=0 (lanes spread to its right, -y); the ramp meets the right-most lane
    slope = math.radians(8.0)
    ramp_end = (0.0, -LANE_WIDTH * lanes)
    ramp_start = (-p["ramp_length"] * math.cos(slope), ramp_end[1] - p["ramp_length"] * math.sin(slope))
    nodes = [
        _node("upstream", -p["upstream_length"], 0.0),
        _node("ramp_start", *ramp_start),
        _node("merge", 0.0, 0.0),
        _node("zipper", acc, 0.0, "zipper"),
        _node("downstream", acc + p["downstream_length"], 0.0),
    ]
    speed = p["speed_limit"]
    edges = [
        _edge("main_in", "upstream", "merge", lanes, speed, priority=2),
        _edge("ramp", "ramp_start", "merge", 1, p["ramp_speed_limit"], priority=1, shape=shape([ramp_start, ramp_end])),
        _edge("accel", "merge", "zipper", lanes + 1, speed, priority=2),
        _edge("main_out", "zipper", "downstream", lanes, speed, priority=2),
    ]
    # lane by lane: main -> accel lanes 1.., ramp -> accel lane 0; accel lanes 0 and 1 zip into 0
    links = [("main_in", "accel", i, i + 1) for i in range(lanes)] + [("ramp", "accel", 0, 0)]
    links += [("accel", "main_out", i, max(i - 1, 0)) for i in range(lanes + 1)]
    connections = [element("connection", {"from": a, "to": b, "fromLane": i, "toLane": j}) for a, b, i, j in links]
    net_file = build_net(
        "merge",
        {
            "nodes": document("nodes", nodes),
            "edges": document("edges", edges),
            "connections": document("connections", connections),
        },
    )
    net = read_net(net_file)
    goal = min(200.0, net.getEdge("main_out").getLength() - 1.0)
    via_ramp, via_main = ("ramp", "accel", "main_out"), ("main_in", "accel", "main_out")
    ramp_pos = net.getEdge("ramp").getLength() - 60.0
    main_pos = net.getEdge("main_in").getLength() - 80.0
    templates = [Mission(route=via_ramp, start_lane=0, start_pos=ramp_pos, goal_pos=goal)]
    templates += [Mission(route=via_main, start_lane=i, start_pos=main_pos, goal_pos=goal) for i in range(lanes)]
    routes = {
        "main": BackgroundRoute(via_main),
        "ramp": BackgroundRoute(via_ramp),
        "accel": BackgroundRoute(("accel", "main_out")),
        "downstream": BackgroundRoute(("main_out",)),
    }
    entries = {"main": p["flow_rate"], "ramp": p["ramp_flow_rate"]}
    return _finish("merge", p, n_agents, net_file, templates, routes, entries)


MERGE_DEFAULTS = {
    **common_defaults(density=10.0, flow_rate=900.0, episode_steps=600),  # flow_rate: main road
    "ramp_flow_rate": 200.0,  # background vehicles/hour entering from the on-ramp
    "lanes": 2,  # lanes of the main road (the acceleration section has one more)
    "speed_limit": 25.0,  # main road, m/s
    "ramp_speed_limit": 16.0,  # on-ramp, m/s
    "upstream_length": 400.0,  # main road before the merge (m)
    "ramp_length": 250.0,  # on-ramp (m)
    "accel_length": 150.0,  # acceleration section, ends in the zipper (m)
    "downstream_length": 400.0,  # main road after the zipper; egos' goal is 200 m into it (m)
}


BUILTINS = {
    info.name: info
    for info in [
        ScenarioInfo("loop", "multi-lane ring road with dense looping traffic; endless missions", LOOP_DEFAULTS, _loop),
        ScenarioInfo(
            "intersection",
            "signalised 4-way junction; egos cross or turn from every arm",
            INTERSECTION_DEFAULTS,
            _intersection,
        ),
        ScenarioInfo(
            "intersection_unsignalised",
            "4-way junction without signals (priority or right-before-left)",
            UNSIGNALISED_DEFAULTS,
            _intersection_unsignalised,
        ),
        ScenarioInfo(
            "roundabout",
            "4-arm roundabout; egos enter at one arm and leave at another",
            ROUNDABOUT_DEFAULTS,
            _roundabout,
        ),
        ScenarioInfo(
            "merge", "2-lane highway with an on-ramp, acceleration lane and zipper merge", MERGE_DEFAULTS, _merge
        ),
    ]
}
