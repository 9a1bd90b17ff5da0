"""K copies ("scenes") of a built scenario in ONE SUMO network, for K environments per process.

libsumo runs one simulation per process, but one simulation can hold K disjoint copies of a
road network. `replicate(built, K)` writes a network holding K copies of `built.net_file`,
scene k shifted by `(k * pitch, 0)` and every id of scene k prefixed `s{k}_` (edges, lanes,
junctions, internal junction lanes, traffic lights, roundabouts, TAZs), and rewrites the
route files (and additional files) the same way: each vehicle, flow, trip and route exists
once per scene, under the scene's prefix, on the scene's edges; vTypes are written once and
shared (so `EGO_TYPE` stays as it is).

Why not netconvert: `netconvert -s net.xml --prefix s1_ --offset.x ...` followed by
`netconvert -s a,b,...` reproduces networks that this SUMO version's netconvert built with
the same options (the built-ins), but it recomputes every junction's internal lanes, so a
network written by another SUMO version or by netedit can come out different (the
Ingolstadt game network loses and gains internal lanes at its signalised crossing), and
merging geo-referenced networks maps each copy back through its own netOffset, so the
shifted copies land on top of each other again. The copies here are written from the
source XML instead, shifting x as decimal text by a whole number of metres, so each
scene's lanes, junctions, connections and traffic-light programs are exactly the source's.
SUMO itself loads the merged network once, when it is built, as a check.

Everything lands under `cache.cache_dir() / "scenes"`, in a folder named by a hash of the
source network's content, K, the gap and the SUMO version; the rewritten route files are
content-hashed files in that folder.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import gzip
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

from .cache import cache_dir, publish, sumo_binary, sumo_version, write_cached
from .errors import ScenarioError
from .spec import BuiltScenario

FORMAT_VERSION = 1  # part of every cache key: bump when the written files change
NET_FILE = "net.net.xml"
META_FILE = "scenes.json"

net_builds = 0
"""How many merged networks this process has written (the tests check that the cache works)."""


@dataclass(frozen=True)
class Scenes:
    """A built scenario replicated K times in one network (see the module docstring).

    `built` simulates all K scenes at once: `built.missions[k * N + i]` is scene k's ego i
    (N = missions per scene), `built.social_missions` likewise. Scene k's ids start with
    `prefixes[k]`; its geometry is the source's shifted by `k * pitch` along x, so it lies in
    `x_range(k)`.
    """

    built: BuiltScenario
    count: int
    prefixes: tuple[str, ...]
    pitch: float  # x distance between consecutive scene origins (m)
    origin_x: float  # smallest x of the source network (m)
    initial_vehicles: tuple[tuple[dict, ...], ...]  # per scene, see `replicate`
    tls: tuple[tuple[str, ...], ...]  # per scene, its traffic-light ids
    width: float = 0.0  # x extent of one scene (m): pitch - gap

    def x_range(self, k: int) -> tuple[float, float]:
        """(xmin, xmax) of scene k's geometry."""
        lo = self.origin_x + k * self.pitch
        return lo, lo + self.width

    def scene_at(self, x: float) -> int:
        """The scene whose x-range (widened by half the gap each side) holds x."""
        gap = self.pitch - self.width
        k = math.floor((x - self.origin_x + gap / 2) / self.pitch)
        return min(max(k, 0), self.count - 1)


def scene_prefix(k: int) -> str:
    return f"s{k}_"


_PREFIX_RE = re.compile(r"^:?s(\d+)_")


def scene_of(vehicle_or_edge_id: str, prefixes: Sequence[str]) -> int:
    """The scene an id (vehicle, route, edge, lane, junction, tls; ':' internal ones too)
    belongs to, from its prefix; ValueError for an id without a scene prefix."""
    if len(prefixes) == 1 and prefixes[0] == "":
        return 0
    m = _PREFIX_RE.match(vehicle_or_edge_id)
    if m is None or int(m.group(1)) >= len(prefixes) or prefixes[int(m.group(1))] != f"s{m.group(1)}_":
        raise ValueError(
            f"{vehicle_or_edge_id!r} has no scene prefix among "
            f"{', '.join(prefixes[:3])}{', ...' if len(prefixes) > 3 else ''}"
        )
    return int(m.group(1))


# ------------------------------------------------------------------------- rewriting rules

ID, SHAPE, X, ARROW, PATH, GEO = "id", "shape", "x", "arrow", "path", "geo"
# What each attribute of each element holds: ids to prefix (space/comma separated; ':'
# internal ids keep their colon first), coordinates to shift, 'a->b' edge pairs, file paths
# (made absolute, the rewritten file lives elsewhere), or geo coordinates (not supported).
# Attributes not named are copied as they are; elements not named raise ScenarioError.
NET_RULES = {
    "edge": {"id": ID, "from": ID, "to": ID, "bidi": ID, "crossingEdges": ID, "shape": SHAPE},
    "lane": {"id": ID, "shape": SHAPE, "outlineShape": SHAPE},
    "neigh": {"lane": ID},
    "stopOffset": {},
    "param": {},
    "request": {},
    "phase": {},
    "tlLogic": {"id": ID},
    "junction": {"id": ID, "incLanes": ID, "intLanes": ID, "x": X, "shape": SHAPE},
    "connection": {"from": ID, "to": ID, "via": ID, "tl": ID, "shape": SHAPE},
    "conflict": {"from": ID, "to": ID},
    "prohibition": {"prohibitor": ARROW, "prohibited": ARROW},
    "roundabout": {"nodes": ID, "edges": ID},
    "taz": {"id": ID, "edges": ID, "shape": SHAPE, "center": SHAPE},
    "tazSource": {"id": ID},
    "tazSink": {"id": ID},
}
NET_ONCE = {"type", "param"}  # top-level elements shared by all scenes (edge types)

_DEMAND = {
    "id": ID,
    "route": ID,
    "from": ID,
    "to": ID,
    "via": ID,
    "fromJunction": ID,
    "toJunction": ID,
    "viaJunctions": ID,
    "fromTaz": ID,
    "toTaz": ID,
    "fromXY": SHAPE,
    "toXY": SHAPE,
    "viaXY": SHAPE,
    "fromLonLat": GEO,
    "toLonLat": GEO,
    "viaLonLat": GEO,
}
_STOP_PLACES = ("busStop", "trainStop", "containerStop", "chargingStation", "parkingArea")
ROUTE_RULES = {
    "route": {"id": ID, "refId": ID, "edges": ID},
    "routeDistribution": {"id": ID, "routes": ID},
    "vehicle": _DEMAND,
    "trip": _DEMAND,
    "flow": _DEMAND,
    "stop": {"lane": ID, "edge": ID, "split": ID, "join": ID, **{p: ID for p in _STOP_PLACES}},
    "param": {},
}
ADDITIONAL_RULES = {
    **ROUTE_RULES,
    "tlLogic": {"id": ID},
    "phase": {},
    "WAUT": {"id": ID},
    "wautSwitch": {},
    "wautJunction": {"wautID": ID, "junctionID": ID},
    **{p: {"id": ID, "lane": ID} for p in _STOP_PLACES},
    "access": {"lane": ID},
    "space": {"x": X},
    **{d: {"id": ID, "lane": ID, "file": PATH} for d in ("inductionLoop", "e1Detector", "instantInductionLoop")},
    **{
        d: {"id": ID, "lane": ID, "lanes": ID, "tl": ID, "to": ID, "file": PATH}
        for d in ("laneAreaDetector", "e2Detector")
    },
    **{d: {"id": ID, "file": PATH} for d in ("entryExitDetector", "e3Detector")},
    "detEntry": {"lane": ID},
    "detExit": {"lane": ID},
    "routeProbe": {"id": ID, "edge": ID, "file": PATH},
    "vaporizer": {"id": ID},
    "calibrator": {"id": ID, "edge": ID, "lane": ID, "routeProbe": ID, "output": PATH},
    "rerouter": {"id": ID, "edges": ID, "pos": SHAPE, "file": PATH},
    "interval": {},
    "closingReroute": {"id": ID},
    "closingLaneReroute": {"id": ID},
    "destProbReroute": {"id": ID},
    "routeProbReroute": {"id": ID},
    "parkingAreaReroute": {"id": ID},
    "variableSpeedSign": {"id": ID, "lanes": ID},
    "step": {},
    "poly": {"id": ID, "shape": SHAPE, "imgFile": PATH, "geo": GEO},
    "poi": {"id": ID, "lane": ID, "x": X, "lon": GEO, "lat": GEO, "imgFile": PATH},
    "taz": NET_RULES["taz"],
    "tazSource": {"id": ID},
    "tazSink": {"id": ID},
}
# shared by every scene, written once: vehicle types and network-wide outputs
DEMAND_ONCE = {"vType", "vTypeDistribution"}
ADDITIONAL_ONCE = DEMAND_ONCE | {"edgeData", "laneData", "timedEvent", "location"}
ONCE_PATHS = {"file", "dest", "output", "imgFile"}  # file attributes of shared elements

_TOKEN = re.compile(r"[^\s,]+")


class _Scene:
    """Rewrites one element tree for one scene: prefix ids, shift x by `dx` (a Decimal)."""

    def __init__(self, prefix: str, dx: Decimal, rules: dict, source: Path, base: Path):
        self.prefix, self.dx, self.rules, self.source, self.base = prefix, dx, rules, source, base

    def id(self, token: str) -> str:
        if token.startswith(":"):
            return ":" + self.prefix + token[1:]
        return self.prefix + token

    def ids(self, value: str) -> str:
        return _TOKEN.sub(lambda m: self.id(m.group(0)), value) if self.prefix else value

    def coord(self, value: str) -> str:
        if not self.dx:
            return value
        try:
            return format(Decimal(value) + self.dx, "f")
        except InvalidOperation:
            raise ScenarioError(f"{self.source}: cannot read the coordinate {value!r}") from None

    def shape(self, value: str) -> str:
        if not self.dx:
            return value
        points = []
        for point in value.split():
            xyz = point.split(",")
            points.append(",".join([self.coord(xyz[0]), *xyz[1:]]))
        return " ".join(points)

    def attribute(self, tag: str, name: str, value: str) -> str:
        kind = self.rules[tag].get(name)
        if kind == ID:
            return self.ids(value)
        if kind == SHAPE:
            return self.shape(value)
        if kind == X:
            return self.coord(value)
        if kind == ARROW:
            return "->".join(self.ids(part) for part in value.split("->"))
        if kind == PATH:
            return _absolute(value, self.base)
        if kind == GEO and value not in ("", "0", "false", "False"):
            raise ScenarioError(
                f"{self.source}: <{tag} {name}=...> gives geo-coordinates, which "
                "cannot be shifted into scenes; give x,y coordinates, or use "
                "this scenario with num_envs=1"
            )
        return value

    def element(self, el: ET.Element) -> ET.Element:
        if el.tag not in self.rules:
            raise ScenarioError(
                f"{self.source}: element <{el.tag}> cannot be replicated into "
                "scenes (its ids and references are not known here); this "
                "scenario works with num_envs=1"
            )
        out = ET.Element(el.tag, {k: self.attribute(el.tag, k, v) for k, v in el.attrib.items()})
        out.extend(self.element(child) for child in el)
        return out


def _absolute(path: str, base: Path) -> str:
    return path if not path or os.path.isabs(path) else str((base / path).resolve())


def _parse(path: Path) -> ET.Element:
    try:
        if str(path).endswith(".gz"):
            with gzip.open(path, "rb") as f:
                return ET.parse(f).getroot()
        return ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ScenarioError(f"cannot read {str(path)!r} as SUMO XML: {exc}") from exc


def _plain_attrs(el: ET.Element) -> dict:
    """Root attributes without XML-namespace ones (the schema location)."""
    return {k: v for k, v in el.attrib.items() if not k.startswith("{")}


def _document(root_tag: str, attrs: dict, children: Iterable[ET.Element]) -> str:
    root = ET.Element(root_tag, attrs)
    root.extend(children)
    ET.indent(root, space="    ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# ----------------------------------------------------------------------------- the network


def _x_extent(root: ET.Element) -> tuple[float, float]:
    """Smallest and largest x of the network: its convBoundary and every shape in it."""
    xs = []
    loc = root.find("location")
    if loc is not None and (boundary := loc.get("convBoundary")):
        b = [float(v) for v in boundary.split(",")]
        xs += [b[0], b[2]]
    for el in root.iter():
        for name in ("shape", "outlineShape"):
            if shape := el.get(name):
                xs += [float(p.split(",")[0]) for p in shape.split()]
        if el.tag == "junction" and (x := el.get("x")):
            xs.append(float(x))
    if not xs:
        raise ScenarioError("the network has no geometry (no location, lanes or junctions)")
    return min(xs), max(xs)


def _merged_net(root: ET.Element, count: int, pitch: int, source: Path) -> str:
    """The network text holding `count` copies of `root`, scene k shifted by k * pitch."""
    scenes = [_Scene(scene_prefix(k), Decimal(k * pitch), NET_RULES, source, source.parent) for k in range(count)]
    children: list[ET.Element] = []
    for el in root:
        if el.tag == "location":
            loc = ET.Element("location", dict(el.attrib))
            if boundary := el.get("convBoundary"):
                b = boundary.split(",")
                b[2] = format(Decimal(b[2]) + Decimal((count - 1) * pitch), "f")
                loc.set("convBoundary", ",".join(b))
            children.append(loc)
        elif el.tag in NET_ONCE:
            children.append(copy.deepcopy(el))
        else:
            children.extend(s.element(el) for s in scenes)
    # SUMO wants the elements grouped by kind (edges, then tlLogics, junctions, ...): sort
    # stably by the position of each kind's first appearance in the source
    first: dict[str, int] = {}
    for el in root:
        first.setdefault(el.tag, len(first))
    children.sort(key=lambda el: first[el.tag])
    return _document("net", _plain_attrs(root), children)


@functools.lru_cache(maxsize=32)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:20]


@functools.lru_cache(maxsize=32)
def _net_facts(path: str, mtime_ns: int, size: int) -> tuple[float, float, tuple[str, ...]]:
    """(xmin, xmax, traffic-light ids) of a network file."""
    root = _parse(Path(path))
    xmin, xmax = _x_extent(root)
    tls = tuple(dict.fromkeys(el.get("id", "") for el in root.findall("tlLogic")))
    return xmin, xmax, tls


def _stat_key(path: Path) -> tuple[str, int, int]:
    st = os.stat(path)
    return str(path), st.st_mtime_ns, st.st_size


def _check_loads(net: Path, folder: Path) -> None:
    """Let SUMO load the merged network once: a clear error now rather than at env start."""
    env = {**os.environ, "SUMO_HOME": str(Path(sumo_binary("sumo")).parent.parent)}
    done = subprocess.run(
        [sumo_binary("sumo"), "-n", str(net), "--end", "0", "--no-step-log", "true", "--no-warnings", "true"],
        cwd=folder,
        capture_output=True,
        text=True,
        env=env,
    )
    if done.returncode != 0:
        raise ScenarioError(
            f"SUMO cannot load the replicated network {str(net)!r} (exit {done.returncode}):\n{done.stderr.strip()}"
        )


def _build_net(source: Path, name: str, count: int, gap: float) -> tuple[Path, dict]:
    """The cached merged network for `count` scenes and its facts (pitch, origin, tls)."""
    global net_builds
    key = hashlib.sha256(
        json.dumps([_file_digest(*_stat_key(source)), count, gap, sumo_version(), FORMAT_VERSION]).encode()
    ).hexdigest()[:20]
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", name)[:40]
    final = cache_dir() / "scenes" / f"{stem}-x{count}-{key}"
    if (final / NET_FILE).is_file() and (final / META_FILE).is_file():
        return final / NET_FILE, json.loads((final / META_FILE).read_text())
    xmin, xmax, tls = _net_facts(*_stat_key(source))
    pitch = math.ceil(xmax - xmin + gap)  # whole metres: shifted coordinates stay exact
    meta = {
        "pitch": pitch,
        "origin_x": xmin,
        "width": xmax - xmin,
        "tls": list(tls),
        "source": str(source),
        "count": count,
        "gap": gap,
    }
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{stem}-", dir=final.parent))
    try:
        net_builds += 1
        (tmp / NET_FILE).write_text(_merged_net(_parse(source), count, pitch, source))
        _check_loads(tmp / NET_FILE, tmp)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
        publish(tmp, final, NET_FILE)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final / NET_FILE, meta


# ------------------------------------------------------------------ route and additional files


def _is_time(value: str | None) -> bool:
    if value is None:
        return False
    try:
        float(value)
        return True
    except (TypeError, ValueError):
        return False


def _hoist_inline_routes(root: ET.Element, taken: set, source: Path) -> bool:
    """Give each <vehicle>'s own <route>/<routeDistribution> child an id and move it right
    before the vehicle, which then refers to it; True if any was moved."""
    moved = False
    for i, vehicle in reversed(list(enumerate(root))):
        inline = [c for c in vehicle if c.tag in ("route", "routeDistribution")]
        if vehicle.tag != "vehicle" or not inline:
            continue
        if vehicle.get("route") or len(inline) > 1:
            raise ScenarioError(
                f"{source}: vehicle {vehicle.get('id')!r} has a route attribute "
                "and a <route> child, or several <route> children"
            )
        route, rid = inline[0], f"{vehicle.get('id')}__route"
        while rid in taken:
            rid += "_"
        taken.add(rid)
        route.set("id", rid)
        if route.tag == "routeDistribution":
            for n, r in enumerate(route.findall("route")):
                if not r.get("id") and not r.get("refId"):
                    r.set("id", f"{rid}#{n}")
        vehicle.remove(route)
        vehicle.set("route", rid)
        root.insert(i, route)
        moved = True
    return moved


def _demand(
    root: ET.Element, scenes: Sequence[_Scene], once: set, source: Path
) -> tuple[list[ET.Element], list[list[ET.Element]]]:
    """Rewritten top-level elements (source order; each one's K copies together, so the
    departures stay sorted) and, per scene, its <vehicle> elements."""
    out: list[ET.Element] = []
    vehicles: list[list[ET.Element]] = [[] for _ in scenes]
    for el in root:
        if not isinstance(el.tag, str):  # a comment
            continue
        if el.tag in once:
            shared = copy.deepcopy(el)
            for node in shared.iter():
                for name in ONCE_PATHS & set(node.attrib):
                    node.set(name, _absolute(node.attrib[name], source.parent))
            out.append(shared)
            continue
        if el.tag in ("person", "personFlow", "container", "containerFlow"):
            raise ScenarioError(
                f"{source}: <{el.tag}> elements (persons, containers) cannot be "
                "replicated into scenes; this scenario works with num_envs=1"
            )
        for k, scene in enumerate(scenes):
            copy_ = scene.element(el)
            if copy_.tag == "vehicle":
                vehicles[k].append(copy_)
            out.append(copy_)
    return out, vehicles


def _initial(vehicle: ET.Element) -> dict | None:
    """vehicle.add's arguments for a <vehicle> with a fixed departure and a route id."""
    if not vehicle.get("route") or not _is_time(vehicle.get("depart")):
        return None
    return {
        "id": vehicle.get("id"),
        "route": vehicle.get("route"),
        "type": vehicle.get("type", "DEFAULT_VEHTYPE"),
        "departLane": vehicle.get("departLane", "first"),
        "departPos": vehicle.get("departPos", "base"),
        "departSpeed": vehicle.get("departSpeed", "0"),
        "depart": vehicle.get("depart"),
        # stops on a lane, kept so that a lone scene reset brings them back
        "stops": [dict(stop.attrib) for stop in vehicle.findall("stop") if stop.get("lane")],
    }


def _defined_ids(roots: Iterable[ET.Element]) -> set:
    return {el.get("id") for root in roots for el in root.iter() if el.get("id")}


def _rewrite_files(
    paths: Sequence[Path],
    prefixes: Sequence[str],
    pitch: int,
    rules: dict,
    folder: Path,
    suffix: str,
    once: set,
    force: bool,
) -> tuple[list[Path], list[list[dict]]]:
    """Rewrite each file for all scenes into `folder` (content-hashed names); per scene the
    initial vehicles. With `force=False` (one scene, no prefix) a file is only rewritten
    when it holds vehicles with inline routes; otherwise its path is kept."""
    paths = [Path(p) for p in paths]
    key = json.dumps(
        [[str(p), _file_digest(*_stat_key(p))] for p in paths] + [list(prefixes), pitch, suffix, force, FORMAT_VERSION]
    )
    manifest = folder / f"files-{hashlib.sha256(key.encode()).hexdigest()[:20]}.json"
    if manifest.is_file():  # rewritten before: the files and the vehicles they hold
        done = json.loads(manifest.read_text())
        if all(Path(f).is_file() for f in done["files"]):
            return [Path(f) for f in done["files"]], done["initial"]
    files, initial = _rewrite(paths, prefixes, pitch, rules, folder, suffix, once, force)
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".files-", suffix=".json", dir=folder)
    with os.fdopen(fd, "w") as f:
        json.dump({"files": [str(f) for f in files], "initial": initial}, f)
    os.chmod(tmp, 0o644)
    os.replace(tmp, manifest)
    return files, initial


def _rewrite(
    paths: Sequence[Path],
    prefixes: Sequence[str],
    pitch: int,
    rules: dict,
    folder: Path,
    suffix: str,
    once: set,
    force: bool,
) -> tuple[list[Path], list[list[dict]]]:
    roots = [_parse(p) for p in paths]
    taken = _defined_ids(roots)
    files: list[Path] = []
    initial: list[list[dict]] = [[] for _ in prefixes]
    for path, root in zip(paths, roots, strict=True):
        scenes = [_Scene(p, Decimal(k * pitch), rules, path, path.parent) for k, p in enumerate(prefixes)]
        moved = _hoist_inline_routes(root, taken, path)
        children, vehicles = _demand(root, scenes, once, path)
        for k, vs in enumerate(vehicles):
            initial[k] += [d for d in map(_initial, vs) if d is not None]
        if not force and not moved:
            files.append(path)
            continue
        stem = re.sub(r"[^A-Za-z0-9_-]", "_", path.name.split(".")[0])[:40] or "routes"
        text = _document(root.tag, _plain_attrs(root), children)
        files.append(write_cached(folder, stem, suffix, text))
    return files, initial


def _additional_files(sumo_args: Sequence[str]) -> tuple[int | None, list[Path]]:
    """(index of the --additional-files value in sumo_args, the files it names)."""
    for i, arg in enumerate(sumo_args):
        if arg in ("--additional-files", "-a") and i + 1 < len(sumo_args):
            return i + 1, [Path(p) for p in re.split(r"[,\s]+", sumo_args[i + 1]) if p]
    if any(a.startswith("--additional-files=") for a in sumo_args):
        raise ScenarioError("give --additional-files and its value as two sumo_args entries")
    return None, []


# --------------------------------------------------------------------------------- replicate


def replicate(built: BuiltScenario, count: int, gap: float = 300.0) -> Scenes:
    """K = `count` scenes of `built` in one network, `gap` metres apart along x.

    count == 1 returns `built` itself (a route file with vehicles whose routes are inline
    children is rewritten so that those routes get ids). The result's `initial_vehicles[k]`
    lists scene k's `<vehicle>` entries with a fixed departure time, as dicts of
    vehicle.add's arguments: id, route (a route id in the route files), type, departLane,
    departPos, departSpeed (strings, SUMO's defaults where the file gives none) and depart
    (the time the file gives). Trips and flows are not listed.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ScenarioError(f"count must be an int >= 1 (the number of scenes), got {count!r}")
    if not isinstance(gap, (int, float)) or isinstance(gap, bool) or not 0 <= gap < 1e6:
        raise ScenarioError(f"gap must be a number of metres from 0 to 1e6, got {gap!r}")
    source = Path(built.net_file).resolve()
    arg_at, additional = _additional_files(built.sumo_args)
    if count == 1:
        xmin, xmax, tls = _net_facts(*_stat_key(source))
        try:
            routes, initial = _rewrite_files(
                built.route_files,
                ("",),
                0,
                ROUTE_RULES,
                cache_dir() / "scenes" / "single",
                ".rou.xml",
                DEMAND_ONCE,
                force=False,
            )
        except ScenarioError:  # what cannot be copied into scenes still runs as one scene, as
            # given; a lone reset of it then re-adds no route-file vehicles (reset() reloads them)
            routes, initial = list(built.route_files), [[]]
        if routes != list(built.route_files):
            built = dataclasses.replace(built, route_files=tuple(routes))
        return Scenes(
            built=built,
            count=1,
            prefixes=("",),
            pitch=float(math.ceil(xmax - xmin + gap)),
            origin_x=xmin,
            initial_vehicles=(tuple(initial[0]),),
            tls=(tls,),
            width=xmax - xmin,
        )
    net, meta = _build_net(source, built.name, count, float(gap))
    pitch, folder = meta["pitch"], net.parent
    prefixes = tuple(scene_prefix(k) for k in range(count))
    routes, initial = _rewrite_files(
        built.route_files, prefixes, pitch, ROUTE_RULES, folder, ".rou.xml", DEMAND_ONCE, force=True
    )
    sumo_args = tuple(built.sumo_args)
    if additional and arg_at is not None:
        adds, more = _rewrite_files(
            additional, prefixes, pitch, ADDITIONAL_RULES, folder, ".add.xml", ADDITIONAL_ONCE, force=True
        )
        initial = [a + b for a, b in zip(initial, more, strict=True)]
        sumo_args = (*sumo_args[:arg_at], ",".join(map(str, adds)), *sumo_args[arg_at + 1 :])

    def shifted(missions) -> tuple:
        return tuple(dataclasses.replace(m, route=tuple(p + e for e in m.route)) for p in prefixes for m in missions)

    merged = dataclasses.replace(
        built,
        net_file=net,
        route_files=tuple(routes),
        missions=shifted(built.missions),
        social_missions=shifted(built.social_missions),
        sumo_args=sumo_args,
    )
    return Scenes(
        built=merged,
        count=count,
        prefixes=prefixes,
        pitch=float(pitch),
        origin_x=meta["origin_x"],
        initial_vehicles=tuple(map(tuple, initial)),
        tls=tuple(tuple(p + t for t in meta["tls"]) for p in prefixes),
        width=meta["width"],
    )
