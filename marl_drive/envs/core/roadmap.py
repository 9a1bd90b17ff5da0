"""The static map: lane attributes and each mission's route geometry, computed once.

A route is measured in *route metres*: edge `i` of the route starts at `offsets[i]`, and
consecutive edges are joined by the length of the junction lane between them. For every
lane index `k` we resample the route's lane-`k` centreline (clamped to the lanes each edge
has) at a fixed spacing, so waypoints, progress and lane headings become array lookups.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sumolib

# fields of one resampled path point: position, unit heading (x, y pairs, so that a point
# reads as two complex numbers z = x + iy and u = exp(i * heading)), lane attributes
PX, PY, PUX, PUY, PWIDTH, PSPEED, PNLANES = range(7)
N_PATH_FIELDS = 8  # one spare so each point is 4 complex128 numbers


@dataclass
class RoutePaths:
    """Route geometry for all egos, padded to a common length.

    `points[a, k, j]` is the j-th point (spacing `spacing`, route metres j*spacing) of ego
    a's route along lane index k.
    """

    spacing: float
    points: np.ndarray  # (n_agents, max_lanes, max_points, N_PATH_FIELDS) float64
    n_points: np.ndarray  # (n_agents,) valid points per ego
    offsets: list[np.ndarray]  # per ego: (len(route)+1,) route metres at each edge start
    edge_length: list[np.ndarray]  # per ego: (len(route),)
    length: np.ndarray  # (n_agents,) total route length, metres
    on_route: np.ndarray  # (n_agents, n_edges + 1) bool: edge row is on the ego's route


class RoadMap:
    """Lane attributes of a SUMO network, read once with sumolib."""

    def __init__(self, net_file: str | Path):
        self.net = sumolib.net.readNet(str(net_file), withInternal=True)
        # every lane (internal ones included) gets a row; `lane_row[lane_id]` finds it
        self.lane_row: dict[str, int] = {}
        speed, internal, edge_row = [], [], []
        self.edge_row: dict[str, int] = {}
        for edge in self.net.getEdges(withInternal=True):
            e = self.edge_row.setdefault(edge.getID(), len(self.edge_row))
            for lane in edge.getLanes():
                self.lane_row[lane.getID()] = len(speed)
                speed.append(lane.getSpeed())
                internal.append(edge.getID().startswith(":"))
                edge_row.append(e)
        # one extra row at the end stands for "no lane" (off the road): lookups of -1 hit it
        self.lane_speed = np.array(speed + [0.0])
        self.lane_internal = np.array(internal + [False])
        self.lane_edge = np.array(edge_row + [len(self.edge_row)])
        self.max_lanes = max(len(e.getLanes()) for e in self.net.getEdges(withInternal=False))

    def _junction_lane(self, edge, next_edge, lane_index: int):
        """The internal lane joining `edge` (from lane `lane_index`, if it can) to `next_edge`."""
        conns = edge.getOutgoing().get(next_edge, [])
        if not conns:
            raise ValueError(f"edge {edge.getID()!r} is not connected to {next_edge.getID()!r}")
        best = min(conns, key=lambda c: abs(c.getFromLane().getIndex() - lane_index))
        via = best.getViaLaneID()
        return self.net.getLane(via) if via else None

    def route_paths(self, routes: list[tuple[str, ...]], spacing: float) -> RoutePaths:
        offsets, lengths, per_route = [], [], []
        for route in routes:
            edges = [self.net.getEdge(e) for e in route]
            elen = np.array([e.getLength() for e in edges])
            gaps = np.zeros(len(edges))
            for i in range(len(edges) - 1):
                via = self._junction_lane(edges[i], edges[i + 1], 0)
                gaps[i] = via.getLength() if via is not None else 0.0
            off = np.concatenate(([0.0], np.cumsum(elen + gaps)))
            offsets.append(off)
            lengths.append(elen)
            per_route.append([self._lane_path(edges, off, k, spacing) for k in range(self.max_lanes)])
        n_points = np.array([p[0].shape[0] for p in per_route])
        points = np.zeros((len(routes), self.max_lanes, n_points.max(), N_PATH_FIELDS))
        for a, paths in enumerate(per_route):
            for k, p in enumerate(paths):
                points[a, k, : p.shape[0]] = p
                points[a, k, p.shape[0]:] = p[-1]  # pad with the last point
        on_route = np.zeros((len(routes), len(self.edge_row) + 1), bool)
        for a, route in enumerate(routes):
            on_route[a, [self.edge_row[e] for e in route]] = True
        return RoutePaths(spacing, points, n_points, offsets, lengths,
                          np.array([o[-1] for o in offsets]), on_route)

    def _lane_path(self, edges, off: np.ndarray, k: int, spacing: float) -> np.ndarray:
        s_parts, xy_parts, attr_s, attrs = [], [], [], []
        for i, edge in enumerate(edges):
            lanes = edge.getLanes()
            lane = lanes[min(k, len(lanes) - 1)]
            s_parts.append(_scaled_arclength(lane.getShape(), lane.getLength()) + off[i])
            xy_parts.append(np.asarray(lane.getShape(), float)[:, :2])
            attr_s.append(off[i])
            attrs.append((lane.getWidth(), lane.getSpeed(), len(lanes)))
            if i + 1 < len(edges):
                via = self._junction_lane(edge, edges[i + 1], lane.getIndex())
                if via is not None and len(via.getShape()) > 2:
                    inner = np.asarray(via.getShape(), float)[1:-1, :2]
                    start, end = off[i] + edge.getLength(), off[i + 1]
                    s_via = _scaled_arclength(via.getShape(), end - start)[1:-1] + start
                    s_parts.append(s_via)
                    xy_parts.append(inner)
        s = np.concatenate(s_parts)
        xy = np.concatenate(xy_parts)
        s, keep = np.unique(s, return_index=True)  # strictly increasing for interpolation
        xy = xy[keep]
        grid = np.arange(0.0, off[-1] + 1e-9, spacing)
        x = np.interp(grid, s, xy[:, 0])
        y = np.interp(grid, s, xy[:, 1])
        # heading of the centreline at each grid point, from a small look-ahead
        ahead = np.minimum(grid + 0.5 * spacing, s[-1])
        behind = np.maximum(grid - 0.5 * spacing, s[0])
        dx = np.interp(ahead, s, xy[:, 0]) - np.interp(behind, s, xy[:, 0])
        dy = np.interp(ahead, s, xy[:, 1]) - np.interp(behind, s, xy[:, 1])
        heading = np.arctan2(dy, dx)
        edge_of = np.searchsorted(np.asarray(attr_s), grid, side="right") - 1
        attr = np.asarray(attrs, float)[edge_of]  # (m, 3)
        return np.column_stack((x, y, np.cos(heading), np.sin(heading), attr, np.zeros_like(x)))


def _scaled_arclength(shape, length: float) -> np.ndarray:
    """Arclength along `shape`, scaled so that its end is `length` (SUMO lane metres)."""
    pts = np.asarray(shape, float)[:, :2]
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    return s * (length / s[-1]) if s[-1] > 0 else s
