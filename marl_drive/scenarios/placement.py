"""Ego missions on a network: checking them, and placing n egos so that none overlap.

Built-in scenarios give a few mission templates; `place` assigns them round-robin and
staggers egos that share a start edge across its lanes first, then backwards along it by
`ego_spacing`. Missions a user gives are used exactly as given and only checked.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Iterable, Mapping, Sequence
from itertools import pairwise
from typing import Any

import sumolib

from .errors import ScenarioError
from .spec import Mission

MISSION_FIELDS = tuple(f.name for f in dataclasses.fields(Mission))


def ego_vclass(ego_type: Mapping[str, Any]) -> str:
    return str(ego_type.get("vClass", "passenger"))


def ego_spacing(ego_type: Mapping[str, Any]) -> float:
    """Distance between the fronts of two egos staggered on one lane: > length + minGap."""
    return max(10.0, float(ego_type.get("length", 5.0)) + float(ego_type.get("minGap", 2.5)) + 2.5)


def _edge(net: sumolib.net.Net, edge_id: str, where: str) -> sumolib.net.edge.Edge:
    if edge_id.startswith(":"):
        raise ScenarioError(f"{where}: {edge_id!r} is a junction-internal edge; routes list normal edges only")
    if not net.hasEdge(edge_id):
        known = sorted(e.getID() for e in net.getEdges(withInternal=False))
        shown = ", ".join(known[:30]) + (", ..." if len(known) > 30 else "")
        raise ScenarioError(f"{where}: unknown edge {edge_id!r}; the network's edges are: {shown}")
    return net.getEdge(edge_id)


def check_route(net: sumolib.net.Net, route: Sequence[str], vclass: str, where: str) -> None:
    """Raise unless every edge exists and each leads to the next for `vclass`."""
    edges = [_edge(net, e, where) for e in route]
    for a, b in pairwise(edges):
        if b not in a.getAllowedOutgoing(vclass):
            nxt = sorted(e.getID() for e in a.getAllowedOutgoing(vclass))
            raise ScenarioError(
                f"{where}: edge {a.getID()!r} is not connected to {b.getID()!r} "
                f"for {vclass} vehicles; from {a.getID()!r} one can reach: "
                f"{', '.join(nxt) or 'nothing'}"
            )


def start_lanes(net: sumolib.net.Net, route: Sequence[str], vclass: str) -> list[int]:
    """Lanes of route[0] open to `vclass` that lead on to route[1] (all open ones if none do)."""
    edge = net.getEdge(route[0])
    allowed = [lane.getIndex() for lane in edge.getLanes() if lane.allows(vclass)]
    if len(route) == 1:
        return allowed
    nxt = net.getEdge(route[1])
    onward = [i for i in allowed if any(c.getTo() == nxt for c in edge.getLane(i).getOutgoing())]
    return onward or allowed


def to_missions(value: Iterable[Any]) -> list[Mission]:
    """Mission objects from a list of Mission or dicts with Mission's fields."""
    missions = []
    for i, item in enumerate(value):
        if isinstance(item, Mission):
            missions.append(item)
            continue
        if not isinstance(item, Mapping):
            raise ScenarioError(
                f"missions[{i}] must be a Mission or a dict with keys "
                f"{', '.join(MISSION_FIELDS)}, got {type(item).__name__}"
            )
        unknown = sorted(set(item) - set(MISSION_FIELDS))
        if unknown or "route" not in item:
            raise ScenarioError(
                f"missions[{i}]: unknown key(s) {unknown} or no 'route'; a mission "
                f"has keys {', '.join(MISSION_FIELDS)} ('route' required)"
            )
        if isinstance(item["route"], str) or not isinstance(item["route"], (list, tuple)):
            raise ScenarioError(f"missions[{i}]['route'] must be a list of edge ids, got {item['route']!r}")
        try:
            missions.append(Mission(**item))
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"missions[{i}]: {exc}") from exc
    for i, m in enumerate(missions):
        for name in ("start_lane", "start_pos", "goal_pos", "start_speed"):
            v = getattr(m, name)
            kind = numbers.Integral if name == "start_lane" else numbers.Real
            if not (isinstance(v, kind) and not isinstance(v, bool) or (v is None and name == "goal_pos")):
                raise ScenarioError(
                    f"missions[{i}].{name} must be {'an int' if kind is numbers.Integral else 'a number'}, got {v!r}"
                )
    return missions


def check_missions(
    net: sumolib.net.Net, missions: Sequence[Mission], n_agents: int, ego_type: Mapping[str, Any]
) -> tuple[Mission, ...]:
    """The first n_agents of a user's missions, after checking they are drivable and apart."""
    if len(missions) < n_agents:
        raise ScenarioError(
            f"{len(missions)} mission(s) given for n_agents={n_agents}; give at "
            f"least {n_agents} (one per ego) or missions=None for the defaults"
        )
    vclass, length = ego_vclass(ego_type), float(ego_type.get("length", 5.0))
    missions = tuple(missions[:n_agents])
    for i, m in enumerate(missions):
        where = f"missions[{i}]"
        check_route(net, m.route, vclass, where)
        first, last = net.getEdge(m.route[0]), net.getEdge(m.route[-1])
        lanes = [lane.getIndex() for lane in first.getLanes() if lane.allows(vclass)]
        if m.start_lane not in lanes:
            raise ScenarioError(
                f"{where}: start_lane {m.start_lane} of edge {first.getID()!r} is "
                f"not a lane for {vclass} vehicles; valid lanes: {lanes}"
            )
        if not length <= m.start_pos <= first.getLength():
            raise ScenarioError(
                f"{where}: start_pos {m.start_pos} is outside edge "
                f"{first.getID()!r}; valid: {length} (ego length) to "
                f"{first.getLength():.1f} m"
            )
        if m.goal_pos is not None and not 0 <= m.goal_pos <= last.getLength():
            raise ScenarioError(
                f"{where}: goal_pos {m.goal_pos} is outside the last edge "
                f"{last.getID()!r}; valid: 0 to {last.getLength():.1f} m or None"
            )
        if m.start_speed < 0:
            raise ScenarioError(f"{where}: start_speed must be >= 0, got {m.start_speed}")
    gap = length + float(ego_type.get("minGap", 2.5))
    for i, a in enumerate(missions):
        for j, b in enumerate(missions[:i]):
            apart = abs(a.start_pos - b.start_pos)
            if (a.route[0], a.start_lane) == (b.route[0], b.start_lane) and apart < gap:
                raise ScenarioError(
                    f"missions[{j}] and missions[{i}] start {apart:.1f} m apart on "
                    f"lane {a.start_lane} of edge {a.route[0]!r}; egos need at "
                    f"least {gap:.1f} m (ego length + minGap)"
                )
    return missions


class Slots:
    """Start positions taken so far, to find the next free one on an edge."""

    def __init__(self, spacing: float, min_pos: float):
        self.spacing, self.min_pos = spacing, min_pos
        self.taken: dict[tuple[str, int], list[float]] = {}

    def find(self, edge: str, lanes: Sequence[int], pos: float) -> tuple[int, float] | None:
        """The first free (lane, pos): across `lanes` at `pos`, then a spacing further back, ..."""
        row = 0
        while (p := pos - row * self.spacing) >= self.min_pos:
            for lane in lanes:
                if all(abs(p - q) >= self.spacing for q in self.taken.get((edge, lane), ())):
                    self.taken.setdefault((edge, lane), []).append(p)
                    return lane, round(p, 2)
            row += 1
        return None


def place(
    net: sumolib.net.Net, templates: Sequence[Mission], n_agents: int, ego_type: Mapping[str, Any]
) -> tuple[Mission, ...]:
    """n_agents missions from `templates` (round-robin), staggered so that no two overlap."""
    vclass = ego_vclass(ego_type)
    slots = Slots(ego_spacing(ego_type), float(ego_type.get("length", 5.0)) + 0.5)
    missions = []
    for k, t in enumerate(templates):
        check_route(net, t.route, vclass, f"mission template {k}")
    for i in range(n_agents):
        t = templates[i % len(templates)]
        lanes = start_lanes(net, t.route, vclass)
        lanes = [t.start_lane] * (t.start_lane in lanes) + [x for x in lanes if x != t.start_lane]
        slot = slots.find(t.route[0], lanes, min(t.start_pos, net.getEdge(t.route[0]).getLength()))
        if slot is None:
            raise ScenarioError(
                f"no room for ego_{i} on edge {t.route[0]!r} "
                f"({net.getEdge(t.route[0]).getLength():.0f} m): {n_agents} egos "
                "do not fit; use fewer agents or longer roads (see the scenario's "
                "length parameters)"
            )
        missions.append(dataclasses.replace(t, start_lane=slot[0], start_pos=slot[1]))
    return tuple(missions)


def choose_missions(
    net: sumolib.net.Net, params: Mapping[str, Any], n_agents: int, templates: Sequence[Mission]
) -> tuple[Mission, ...]:
    """The user's missions (checked) if `params["missions"]` is set, else placed templates."""
    if params["missions"] is not None:
        return check_missions(net, to_missions(params["missions"]), n_agents, params["ego_type"])
    return place(net, templates, n_agents, params["ego_type"])
