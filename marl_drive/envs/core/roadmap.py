"""The static map: lane attributes and each mission's route geometry, computed once.

A route is measured in *route metres*: edge `i` of the route starts at `offsets[i]`, and
consecutive edges are joined by the shortest chain of junction lanes between them. On a
longer chain (another connection between the same two edges) route metres advance slower
than the vehicle, scaled by chain length, so that progress never runs ahead of the metres
driven and never jumps where the vehicle leaves the junction.

A *track* is a sequence of lanes, one per route edge, linked by SUMO's connections: it is
where a vehicle that keeps its lane goes. Every lane of every route edge lies on a track
(`track_of[a, i, lane]`; a lane no earlier track reaches starts a new one). Each track's
centreline, junction lanes included, is resampled at a fixed spacing, so waypoints,
progress and lane headings become array lookups.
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

    `points[a, t, j]` is the j-th point (spacing `spacing`, route metres j*spacing) of
    ego a's track t; `track_of[a, i, k]` is the track through lane k of route edge i (-1
    where edge i has no lane k).
    """

    spacing: float
    points: np.ndarray  # (n_agents, max_tracks, max_points, N_PATH_FIELDS) float64
    track_of: np.ndarray  # (n_agents, max_route_edges, max_lanes) int64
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
        speed: list[float] = []
        internal: list[bool] = []
        edge_row: list[int] = []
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
        # junction lanes: metres from the start of their chain (a connection's via lanes), and
        # the chain's whole length
        offset = np.zeros(len(speed) + 1)
        chain_length = np.ones(len(speed) + 1)
        for edge in self.net.getEdges(withInternal=False):
            for conns in edge.getOutgoing().values():
                for conn in conns:
                    chain = self._chain(conn)
                    start, total = 0.0, sum(lane.getLength() for lane in chain)
                    for lane in chain:
                        offset[self.lane_row[lane.getID()]] = start
                        chain_length[self.lane_row[lane.getID()]] = max(total, 1e-6)
                        start += lane.getLength()
        self.lane_junction_offset = offset
        self.lane_chain_length = chain_length
        self.max_lanes = max(len(e.getLanes()) for e in self.net.getEdges(withInternal=False))

    def _chain(self, conn) -> list:
        """The junction (internal) lanes a connection drives through, in order."""
        chain, via = [], conn.getViaLaneID()
        while via:
            lane = self.net.getLane(via)
            chain.append(lane)
            outs = lane.getOutgoing()
            via = outs[0].getViaLaneID() if outs else ""
        return chain

    def _connections(self, edge, next_edge) -> list:
        conns = edge.getOutgoing().get(next_edge, [])
        if not conns:
            raise ValueError(f"edge {edge.getID()!r} is not connected to {next_edge.getID()!r}")
        return conns

    def route_paths(self, routes: list[tuple[str, ...]], spacing: float) -> RoutePaths:
        offsets, lengths, per_route = [], [], []
        tracks_of = []
        for route in routes:
            edges = [self.net.getEdge(e) for e in route]
            elen = np.array([e.getLength() for e in edges])
            gaps = np.zeros(len(edges))
            for i in range(len(edges) - 1):
                gaps[i] = min(
                    sum(lane.getLength() for lane in self._chain(c)) for c in self._connections(edges[i], edges[i + 1])
                )
            off = np.concatenate(([0.0], np.cumsum(elen + gaps)))
            offsets.append(off)
            lengths.append(elen)
            tracks, track_of = self._tracks(edges)
            tracks_of.append(track_of)
            per_route.append([self._track_path(track, off, spacing) for track in tracks])
        n_points = np.array([p[0].shape[0] for p in per_route])
        n_tracks = max(len(p) for p in per_route)
        points = np.zeros((len(routes), n_tracks, n_points.max(), N_PATH_FIELDS))
        for a, paths in enumerate(per_route):
            for k in range(n_tracks):
                p = paths[min(k, len(paths) - 1)]  # spare tracks repeat the last one
                points[a, k, : p.shape[0]] = p
                points[a, k, p.shape[0] :] = p[-1]  # pad with the last point
        track_of = np.full((len(routes), max(len(r) for r in routes), self.max_lanes), -1, np.int64)
        for a, t in enumerate(tracks_of):
            track_of[a, : t.shape[0], : t.shape[1]] = t
        on_route = np.zeros((len(routes), len(self.edge_row) + 1), bool)
        for a, route in enumerate(routes):
            on_route[a, [self.edge_row[e] for e in route]] = True
        return RoutePaths(
            spacing, points, track_of, n_points, offsets, lengths, np.array([o[-1] for o in offsets]), on_route
        )

    def _tracks(self, edges) -> tuple[list, np.ndarray]:
        """Tracks along a route: lists of (edge index, lane, connection to the next edge)."""
        track_of = np.full((len(edges), self.max_lanes), -1, np.int64)
        tracks: list[list] = []
        heads: dict[int, sumolib.net.lane.Lane] = {}  # track -> its lane on the current edge
        for i, edge in enumerate(edges):
            for lane in edge.getLanes():  # lanes no track reached start their own
                if track_of[i, lane.getIndex()] < 0:
                    track_of[i, lane.getIndex()] = len(tracks)
                    heads[len(tracks)] = lane
                    tracks.append([])
            if i + 1 == len(edges):
                for t, lane in heads.items():
                    tracks[t].append((i, lane, None))
                break
            conns = self._connections(edge, edges[i + 1])
            for t, lane in list(heads.items()):
                # the lane's own connection, or the nearest lane's where it has none
                conn = min(conns, key=lambda c: abs(c.getFromLane().getIndex() - lane.getIndex()))
                tracks[t].append((i, lane, conn))
                to = conn.getToLane().getIndex()
                heads[t] = edges[i + 1].getLanes()[to]
                if track_of[i + 1, to] < 0:
                    track_of[i + 1, to] = t
        return tracks, track_of

    def _track_path(self, track, off: np.ndarray, spacing: float) -> np.ndarray:
        s_parts, xy_parts, attr_s, attrs = [], [], [], []
        for i, lane, conn in track:
            s_parts.append(_scaled_arclength(lane.getShape(), lane.getLength()) + off[i])
            xy_parts.append(np.asarray(lane.getShape(), float)[:, :2])
            attr_s.append(off[i])
            attrs.append((lane.getWidth(), lane.getSpeed(), len(lane.getEdge().getLanes())))
            if conn is not None:  # through the junction lanes of this lane's connection
                shape = [p[:2] for via in self._chain(conn) for p in via.getShape()]
                if len(shape) > 2:
                    start, end = off[i] + lane.getLength(), off[i + 1]
                    s_parts.append(_scaled_arclength(shape, end - start)[1:-1] + start)
                    xy_parts.append(np.asarray(shape, float)[1:-1])
        s = np.concatenate(s_parts)
        xy = np.concatenate(xy_parts)
        s, keep = np.unique(s, return_index=True)  # strictly increasing for interpolation
        xy = xy[keep]
        grid = np.arange(0.0, off[-1] + 1e-9, spacing)  # before the track starts: its first point
        x = np.interp(grid, s, xy[:, 0])
        y = np.interp(grid, s, xy[:, 1])
        # heading of the centreline at each grid point, from a small look-ahead
        ahead = np.minimum(grid + 0.5 * spacing, s[-1])
        behind = np.maximum(grid - 0.5 * spacing, s[0])
        dx = np.interp(ahead, s, xy[:, 0]) - np.interp(behind, s, xy[:, 0])
        dy = np.interp(ahead, s, xy[:, 1]) - np.interp(behind, s, xy[:, 1])
        heading = np.arctan2(dy, dx)
        edge_of = np.clip(np.searchsorted(np.asarray(attr_s), grid, side="right") - 1, 0, None)
        attr = np.asarray(attrs, float)[edge_of]  # (m, 3)
        return np.column_stack((x, y, np.cos(heading), np.sin(heading), attr, np.zeros_like(x)))


def _scaled_arclength(shape, length: float) -> np.ndarray:
    """Arclength along `shape`, scaled so that its end is `length` (SUMO lane metres)."""
    pts = np.asarray(shape, float)[:, :2]
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    return s * (length / s[-1]) if s[-1] > 0 else s


class RouteLibrary:
    """Route paths of the vehicles social agents drive, added as routes are met (a captured
    vehicle's route is known only when it reaches a bubble). Rows never move while they are
    in use; the padded arrays are rebuilt when a new route is added, which happens once per
    distinct route. `forget_after(k)` drops every row from k on (between episodes, so that a
    network where every vehicle has a route of its own does not grow the library for ever)."""

    def __init__(self, roadmap: RoadMap, spacing: float):
        self.map, self.spacing = roadmap, spacing
        self.row: dict[tuple[str, ...], int] = {}
        self._parts: list[RoutePaths] = []
        self.points = np.zeros((1, 1, 1, N_PATH_FIELDS))
        self.track_of = np.full((1, 1, 1), -1, np.int64)
        self.n_points = np.ones(1, np.int64)
        self.offsets = np.zeros((1, 2))
        self.edge_len = np.zeros((1, 1))
        self.length = np.zeros(1)
        self.on_route = np.zeros((1, len(roadmap.edge_row) + 1), bool)

    def rows(self, routes) -> list[int]:
        """The rows of `routes` (tuples of edge ids), adding the new ones."""
        new = list(dict.fromkeys(r for r in routes if r not in self.row))
        if new:
            for route in new:
                self.row[route] = len(self._parts)
                self._parts.append(self.map.route_paths([route], self.spacing))
            self._stack()
        return [self.row[r] for r in routes]

    def __len__(self) -> int:
        return len(self._parts)

    def forget_after(self, k: int) -> None:
        """Keep rows 0..k-1 (unchanged) and drop the rest."""
        if k >= len(self._parts):
            return
        self._parts = self._parts[:k]
        self.row = {route: r for route, r in self.row.items() if r < k}
        if self._parts:
            self._stack()

    def _stack(self) -> None:
        parts = self._parts
        n = len(parts)
        tracks = max(p.points.shape[1] for p in parts)
        points = max(p.points.shape[2] for p in parts)
        edges = max(p.track_of.shape[1] for p in parts)
        lanes = max(p.track_of.shape[2] for p in parts)
        self.points = np.zeros((n, tracks, points, N_PATH_FIELDS))
        self.track_of = np.full((n, edges, lanes), -1, np.int64)
        self.offsets = np.zeros((n, edges + 1))
        self.edge_len = np.zeros((n, edges))
        for a, p in enumerate(parts):
            own_tracks, own_points = p.points.shape[1:3]
            self.points[a, :own_tracks, :own_points] = p.points[0]
            self.points[a, own_tracks:, :own_points] = p.points[0, -1]  # spare tracks repeat the last
            self.points[a, :, own_points:] = self.points[a, :, own_points - 1 : own_points]
            self.track_of[a, : p.track_of.shape[1], : p.track_of.shape[2]] = p.track_of[0]
            off = p.offsets[0]
            self.offsets[a, : len(off)] = off
            self.offsets[a, len(off) :] = off[-1]
            self.edge_len[a, : len(p.edge_length[0])] = p.edge_length[0]
        self.n_points = np.array([p.n_points[0] for p in parts], np.int64)
        self.length = np.array([p.length[0] for p in parts])
        self.on_route = np.concatenate([p.on_route for p in parts])
