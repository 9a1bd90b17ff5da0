"""The static part of a recording: the road map (lane shapes and widths, junction shapes,
traffic-light positions) read with sumolib from the scenario's network, and the scene's
route polylines from the core's route paths. Computed once per recorder."""

from __future__ import annotations

import numpy as np


def _ragged(shapes: list) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (k+1,) int32, points (P, 2) float32) of k polylines."""
    offsets = np.zeros(len(shapes) + 1, np.int32)
    offsets[1:] = np.cumsum([len(s) for s in shapes])
    points = np.asarray([p[:2] for s in shapes for p in s], np.float32).reshape(-1, 2)
    return offsets, points


def map_arrays(net, state_offset: dict[str, int]) -> dict[str, np.ndarray]:
    """The map of `net` (a sumolib net, read with internal lanes) as the `map_*` fields.

    `state_offset` maps each traffic light id of `net` to where its links start in the
    concatenated signal-state string recorded per frame; each signal is placed at the end
    of its incoming lane, the links of one lane spread across its width.
    """
    lanes = [lane for edge in net.getEdges(withInternal=True) for lane in edge.getLanes()]
    lane_offsets, lane_xy = _ragged([lane.getShape() for lane in lanes])
    junctions = [node.getShape() for node in net.getNodes() if len(node.getShape()) >= 3]
    junction_offsets, junction_xy = _ragged(junctions)
    tl_ids = list(state_offset)
    xy, heading, link, tls = [], [], [], []
    for t, tls_id in enumerate(tl_ids):
        by_lane: dict = {}
        for in_lane, _out, index in net.getTLS(tls_id).getConnections():
            by_lane.setdefault(in_lane, []).append(index)
        for lane, indices in by_lane.items():
            shape = np.asarray(lane.getShape(), float)[:, :2]
            d = shape[-1] - shape[-2]
            u = d / max(np.hypot(*d), 1e-9)
            normal = np.array([-u[1], u[0]])
            for j, index in enumerate(sorted(indices)):
                across = ((j + 0.5) / len(indices) - 0.5) * lane.getWidth()
                xy.append(shape[-1] - 0.5 * u + across * normal)
                heading.append(np.arctan2(u[1], u[0]))
                link.append(state_offset[tls_id] + index)
                tls.append(t)
    xmin, ymin, xmax, ymax = net.getBoundary()
    return {
        "map_bounds": np.array([xmin, ymin, xmax, ymax], np.float32),
        "map_lane_offsets": lane_offsets,
        "map_lane_xy": lane_xy,
        "map_lane_width": np.array([lane.getWidth() for lane in lanes], np.float32),
        "map_lane_internal": np.array([lane.getEdge().getID().startswith(":") for lane in lanes], bool),
        "map_junction_offsets": junction_offsets,
        "map_junction_xy": junction_xy,
        "map_tl_xy": np.asarray(xy, np.float32).reshape(-1, 2),
        "map_tl_heading": np.asarray(heading, np.float32),
        "map_tl_link": np.asarray(link, np.int32),
        "map_tl_tls": np.asarray(tls, np.int32),
    }


def route_arrays(paths, rows: np.ndarray, dx: float) -> dict[str, np.ndarray]:
    """The centreline of each mission row in `rows` (its first track), shifted by -dx along
    x into the scene's own coordinates, as the `route_*` fields."""
    shapes = []
    for a in rows.tolist():
        pts = paths.points[a, 0, : int(paths.n_points[a]), :2].copy()
        pts[:, 0] -= dx
        shapes.append(pts)
    offsets, xy = _ragged(shapes)
    return {"route_offsets": offsets, "route_xy": xy}
