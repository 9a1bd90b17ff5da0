"""Background traffic as a SUMO route file: vTypes, routes, entry flows, initial population.

Deterministic text for given inputs; SUMO's `--seed` randomises what happens: Poisson
arrivals (`period="exp(rate)"`), the type drawn from the distribution, and where each
initial vehicle appears (`departLane="random"`, `departPos="random_free"`).

Timing rule: the core adds the egos at time 0 and steps once, so every background vehicle
departs at `step_length` or later and `random_free` placement sees the egos.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._xml import document, element
from .cache import write_cached
from .spec import EGO_TYPE

BACKGROUND_TYPE = "background"
"""Id of the vTypeDistribution every background vehicle and flow draws from."""


@dataclass(frozen=True)
class BackgroundRoute:
    """A background route; `repeat` > 0 drives it that many more times (ring roads)."""

    edges: tuple[str, ...]
    repeat: int = 0


def vtype_lines(ego_type: Mapping[str, Any], vehicle_types: Mapping[str, Mapping[str, Any]] | None) -> list[str]:
    """The EGO_TYPE vType and (if given) the background vTypeDistribution."""
    lines = [element("vType", {"id": EGO_TYPE, **ego_type})]
    if vehicle_types:
        members = [
            element("vType", {"id": name, "probability": 1.0, **attrs}, indent=2)
            for name, attrs in vehicle_types.items()
        ]
        lines.append(element("vTypeDistribution", {"id": BACKGROUND_TYPE}, members))
    return lines


def vtypes_file(ego_type: Mapping[str, Any]) -> str:
    """A route file holding only the ego vType (for a user's .sumocfg with its own traffic)."""
    return document("routes", vtype_lines(ego_type, None))


def population(lane_lengths: Mapping[str, float], density: float) -> dict[str, int]:
    """round(density * lane-km) vehicles split over edges in proportion to lane length.

    Largest-remainder rounding, ties broken by edge order: deterministic, sums exactly.
    """
    total_km = sum(lane_lengths.values()) / 1000.0
    total = round(density * total_km)
    if total == 0 or total_km == 0:
        return {e: 0 for e in lane_lengths}
    shares = {e: total * length / 1000.0 / total_km for e, length in lane_lengths.items()}
    counts = {e: int(s) for e, s in shares.items()}
    order = sorted(lane_lengths, key=lambda e: -(shares[e] - counts[e]))
    for e in order[: total - sum(counts.values())]:
        counts[e] += 1
    return counts


def route_file(
    *,
    ego_type: Mapping[str, Any],
    vehicle_types: Mapping[str, Mapping[str, Any]],
    routes: Mapping[str, BackgroundRoute],
    entries: Mapping[str, float],
    counts: Mapping[str, int],
    step_length: float,
) -> str:
    """The whole background route file.

    `routes`: route id -> route. `entries`: route id -> vehicles/hour entering on it.
    `counts`: edge -> number of vehicles placed on it at the start; each uses the routes that
    start on that edge, in turn. All departures are at `step_length` or later.
    """
    depart = math.ceil(step_length * 1000 - 1e-6) / 1000  # SUMO keeps times in ms
    lines = vtype_lines(ego_type, vehicle_types)
    for rid, r in routes.items():
        lines.append(element("route", {"id": rid, "edges": " ".join(r.edges), "repeat": r.repeat or None}))
    starting: dict[str, list[str]] = {}
    for rid, r in routes.items():
        starting.setdefault(r.edges[0], []).append(rid)
    for edge, n in counts.items():
        for k in range(n):
            lines.append(
                element(
                    "vehicle",
                    {
                        "id": f"bg_{edge}_{k}",
                        "type": BACKGROUND_TYPE,
                        "route": starting[edge][k % len(starting[edge])],
                        "depart": depart,
                        "departLane": "random",
                        "departPos": "random_free",
                        "departSpeed": "max",
                    },
                )
            )
    for rid, rate in entries.items():
        if rate > 0:
            lines.append(
                element(
                    "flow",
                    {
                        "id": f"flow_{rid}",
                        "type": BACKGROUND_TYPE,
                        "route": rid,
                        "begin": depart,
                        "period": f"exp({rate / 3600.0:.6g})",
                        "departLane": "best",
                        "departSpeed": "max",
                    },
                )
            )
    return document("routes", lines)


def lane_lengths(net, edges: Sequence[str], vclass: str = "passenger") -> dict[str, float]:
    """Edge -> total length of its lanes open to `vclass` (metres)."""
    out = {}
    for e in edges:
        edge = net.getEdge(e)
        out[e] = sum(lane.getLength() for lane in edge.getLanes() if lane.allows(vclass))
    return out


def write_background(
    folder: Path, net, params: Mapping[str, Any], routes: Mapping[str, BackgroundRoute], entries: Mapping[str, float]
) -> Path:
    """Write (cached by content) the background route file for these params; return its path.

    The initial population covers the edges that some route starts on, `params["density"]`
    vehicles per lane-km.
    """
    starts = list(dict.fromkeys(r.edges[0] for r in routes.values()))
    counts = population(lane_lengths(net, starts), params["density"])
    text = route_file(
        ego_type=params["ego_type"],
        vehicle_types=params["vehicle_types"],
        routes=routes,
        entries=entries,
        counts=counts,
        step_length=params["step_length"],
    )
    return write_cached(folder, "background", ".rou.xml", text)
