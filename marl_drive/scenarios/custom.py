"""A user's own network: a `.net.xml`, or a `.sumocfg` naming a net and maybe route files.

Ego missions are the user's (`missions=`) or drawn at random with `seed`: shortest paths
between passenger-drivable edges, at least `min_route_length` long, staggered like the
built-ins. Background traffic is the `.sumocfg`'s route files as given (plus a file with
the EGO_TYPE vType), or, when there are none, flows on `background_routes` random routes
and an initial population, as for the built-ins (always the same routes for a given net:
their random draw uses a fixed seed; SUMO's `--seed` randomises the traffic itself).

A user's own route files are not rewritten: vehicles in them that depart at time 0 may be
placed before the egos are (see the timing rule in `traffic.py`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sumolib

from .cache import cache_dir, read_net, write_cached
from .errors import ScenarioError
from .params import check_range, common_defaults
from .placement import Slots, choose_missions, ego_spacing, ego_vclass, start_lanes
from .spec import BuiltScenario, Mission
from .traffic import BackgroundRoute, vtypes_file, write_background

CUSTOM_DEFAULTS = {
    # density, flow_rate and vehicle_types shape the generated background traffic; they are
    # unused when a .sumocfg brings its own route files
    **common_defaults(density=10.0, flow_rate=60.0, episode_steps=1000),
    "min_route_length": 200.0,  # random ego and background routes are at least this long (m)
    "background_routes": 20,  # random routes with entry flows (only when no route files given)
}
EXTENSIONS = (".net.xml", ".net.xml.gz", ".sumocfg")
TRIES_PER_ROUTE = 100


def resolve_path(scenario: str | Path) -> Path:
    """The scenario file as an absolute path, after checking its extension and existence."""
    path = Path(scenario).expanduser()
    if not path.name.endswith(EXTENSIONS):
        from .builtin import BUILTINS

        raise ScenarioError(
            f"scenario path {str(scenario)!r} has the wrong extension: expected a "
            f"SUMO network (.net.xml) or configuration (.sumocfg); built-in "
            f"scenarios: {', '.join(sorted(BUILTINS))}"
        )
    if not path.is_file():
        raise ScenarioError(f"scenario file {str(path)!r} does not exist (looked in {Path.cwd()} for a relative path)")
    return path.resolve()


def _read_sumocfg(path: Path) -> tuple[Path, list[Path], list[Path]]:
    """(net file, route files, additional files) named by a .sumocfg, relative to it."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ScenarioError(f"cannot parse {str(path)!r} as a SUMO configuration: {exc}") from exc

    def files(option: str) -> list[Path]:
        found = [el.get("value", "") for el in root.iter(option)]
        names = [n for v in found for n in v.replace(",", " ").split()]
        paths = [(path.parent / n).resolve() for n in names]
        for p in paths:
            if not p.is_file():
                raise ScenarioError(f"{str(path)!r} names {option} {str(p)!r}, which does not exist")
        return paths

    nets = files("net-file")
    if len(nets) != 1:
        raise ScenarioError(
            f"{str(path)!r} must name exactly one net-file "
            f'(<input><net-file value="x.net.xml"/></input>), found {len(nets)}'
        )
    return nets[0], files("route-files"), files("additional-files")


def _allowed_classes(edge) -> set:
    """The vehicle classes some lane of `edge` allows."""
    return {c for lane in edge.getLanes() for c in lane.getPermissions()}


def _route(net: sumolib.net.Net, start, end, vclass: str, min_length: float) -> tuple[str, ...] | None:
    """Shortest drivable path start -> end if it is at least `min_length` metres long."""
    if start == end:
        return None
    path, _ = net.getShortestPath(start, end, vClass=vclass)
    if path is None or sum(e.getLength() for e in path) < min_length:
        return None
    return tuple(e.getID() for e in path)


def _random_missions(net, drivable: Sequence, n_agents: int, params: dict, seed: int | None) -> tuple[Mission, ...]:
    ego_type = params["ego_type"]
    vclass, length = ego_vclass(ego_type), float(ego_type.get("length", 5.0))
    rng = np.random.default_rng(seed)
    slots = Slots(ego_spacing(ego_type), length + 0.5)
    starts = [e for e in drivable if e.getLength() >= length + 1.0]
    missions = []
    for i in range(n_agents):
        for _ in range(TRIES_PER_ROUTE if starts else 0):
            start, end = starts[int(rng.integers(len(starts)))], drivable[int(rng.integers(len(drivable)))]
            route = _route(net, start, end, vclass, params["min_route_length"])
            if route is None:
                continue
            lanes = start_lanes(net, route, vclass)
            pos = float(rng.uniform(length + 0.5, start.getLength()))
            slot = slots.find(route[0], lanes, pos)
            if slot is not None:
                last = net.getEdge(route[-1]).getLength()
                missions.append(
                    Mission(
                        route=route, start_lane=slot[0], start_pos=slot[1], goal_pos=round(max(last - 5.0, last / 2), 2)
                    )
                )
                break
        else:
            raise ScenarioError(
                f"found no free drivable route of at least {params['min_route_length']} m for "
                f"ego_{i} in {TRIES_PER_ROUTE} tries (the network has {len(drivable)} edges open "
                f"to {vclass} vehicles); lower min_route_length, use fewer agents, or give "
                "missions="
            )
    return tuple(missions)


def _background_routes(net, drivable: Sequence, params: dict) -> tuple[dict, dict]:
    """Random entry routes (fixed seed) and their suffixes, so that every edge on them can
    hold part of the initial population."""
    rng = np.random.default_rng(0)
    found: list[tuple[str, ...]] = []
    wanted = params["background_routes"]
    for _ in range(wanted * 20):
        if len(found) == wanted:
            break
        start, end = drivable[int(rng.integers(len(drivable)))], drivable[int(rng.integers(len(drivable)))]
        route = _route(net, start, end, "passenger", params["min_route_length"])
        if route is not None and route not in found:
            found.append(route)
    if not found:
        raise ScenarioError(
            f"found no drivable route of at least {params['min_route_length']} m "
            f"for background traffic among {len(drivable)} passenger edges; lower "
            "min_route_length or give a .sumocfg with route files"
        )
    routes = {f"random_{i}": BackgroundRoute(r) for i, r in enumerate(found)}
    entries = {rid: params["flow_rate"] for rid in routes}
    covered = {r[0] for r in found}
    for i, r in enumerate(found):
        for k in range(1, len(r)):
            if r[k] not in covered:
                covered.add(r[k])
                routes[f"random_{i}_from_{k}"] = BackgroundRoute(r[k:])
    return routes, entries


def build_custom(path: Path, params: dict, n_agents: int, seed: int | None) -> BuiltScenario:
    """Build a scenario on a user's `.net.xml` or `.sumocfg` (see the module docstring)."""
    check_range(str(path), params, "min_route_length", 0.0)
    check_range(str(path), params, "background_routes", 1, 10000)
    route_files: list[Path] = []
    additional: list[Path] = []
    net_file = path
    if path.name.endswith(".sumocfg"):
        net_file, route_files, additional = _read_sumocfg(path)
    net = read_net(net_file)
    vclass = ego_vclass(params["ego_type"])
    drivable = [e for e in net.getEdges(withInternal=False) if e.getFunction() == "" and e.allows(vclass)]
    if not drivable:
        classes = sorted({c for e in net.getEdges(withInternal=False) for c in _allowed_classes(e)} - {vclass})
        hint = (
            (
                f", or make the egos a class the network allows with ego_type={{'vClass': ...}} "
                f"(its edges allow: {', '.join(classes[:8])})"
            )
            if classes
            else ""
        )
        raise ScenarioError(
            f"network {str(net_file)!r} has no drivable edges (none allows "
            f"{vclass} vehicles); give a road network for cars{hint}"
        )
    if params["missions"] is not None:
        missions = choose_missions(net, params, n_agents, ())
    else:
        missions = _random_missions(net, drivable, n_agents, params, seed)
    folder = cache_dir() / "custom"
    if route_files:
        route_files = [write_cached(folder, "vtypes", ".rou.xml", vtypes_file(params["ego_type"])), *route_files]
    else:
        routes, entries = _background_routes(net, drivable, params)
        route_files = [write_background(folder, net, params, routes, entries)]
    sumo_args = ("--additional-files", ",".join(map(str, additional))) if additional else ()
    return BuiltScenario(
        name=path.name,
        net_file=Path(net_file),
        route_files=tuple(route_files),
        missions=missions,
        step_length=params["step_length"],
        episode_steps=params["episode_steps"],
        action_repeat=params["action_repeat"],
        sumo_args=sumo_args,
        params=params,
    )
