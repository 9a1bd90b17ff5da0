"""Tracking controlled vehicles, the egos and the social fleet's alike: their state from one
step's readings, route progress projected for vehicles we move ourselves, and our own
collision and off-road tests for them (SUMO's reports lag behind `moveToXY`)."""

from __future__ import annotations

import numpy as np

from . import kernels
from .observations import EgoState
from .sim import EgoReadings, VehicleTable

PROJECTION_WINDOW = 20  # route path points searched around the last progress


def project_fronts(
    paths, table: VehicleTable, rows: np.ndarray, moved: np.ndarray, path_of: np.ndarray, progress: np.ndarray
) -> None:
    """Route progress of the slots `moved` (vehicles we place: SUMO may remap their routes)
    from their front bumpers (as SUMO's lane position), projected onto their route paths."""
    rr = rows[moved]
    front = np.zeros(len(progress), complex)
    front[moved] = table.z[rr] + 0.5 * table.length[rr] * table.u[rr]
    kernels.project_progress(
        paths.points, paths.n_points, paths.spacing, front, moved, path_of, progress, PROJECTION_WINDOW
    )


def update_state(
    ego: EgoState,
    live: np.ndarray,
    rows: np.ndarray,
    table: VehicleTable,
    readings: EgoReadings,
    roadmap,
    paths,
    offsets: np.ndarray,
    edge_len: np.ndarray,
    path_of: np.ndarray,
    goal_progress: np.ndarray,
    has_goal: np.ndarray,
    anchor_z: np.ndarray,
    anchor_t: np.ndarray,
    *,
    dt: float,
    now: float,
    init: np.ndarray,
    given: np.ndarray,
    config,
    events: np.ndarray,
) -> None:
    """`ego` of the `live` slots (at `rows` of the table) from this step's readings, and their
    geometric events (`kernels.update_egos`): `offsets` / `edge_len` are the padded route
    offsets of `paths`, `init` marks first readings, `given` slots whose progress is already
    projected; `config` gives the not_moving thresholds."""
    e, r, m, p = ego, readings, roadmap, paths
    kernels.update_egos(
        live,
        path_of,
        rows,
        table.z,
        table.u,
        table.heading,
        table.speed,
        table.length,
        r.lane_row,
        r.lane_index,
        r.lane_pos,
        r.lateral,
        r.route_index,
        r.accel,
        m.lane_speed,
        m.lane_internal,
        m.lane_edge,
        m.lane_junction_offset,
        m.lane_chain_length,
        p.on_route,
        offsets,
        edge_len,
        p.track_of,
        goal_progress,
        has_goal,
        p.points,
        p.n_points,
        p.spacing,
        dt,
        init,
        now,
        given,
        config.not_moving_distance,
        config.not_moving_seconds,
        e.z,
        e.u,
        e.heading,
        e.speed,
        e.accel,
        e.yaw_rate,
        e.lane_index,
        e.tracks,
        e.lateral,
        e.speed_limit,
        e.progress,
        e.distance_to_goal,
        anchor_z,
        anchor_t,
        events,
    )
    if r.signals is not None:
        e.signal[live] = r.signals
    if r.foes is not None:
        e.foes[live], e.foe_mask[live] = r.foes


def collisions_and_off_road(
    slots: np.ndarray, ego: EgoState, table: VehicleTable, raster
) -> tuple[np.ndarray, np.ndarray]:
    """(n,) bool each, for the vehicles we move at `slots`: whose box overlaps another
    vehicle's (oriented boxes), and whose centre is off the road on the map raster."""
    n = len(ego.z)
    hit = np.zeros(n, bool)
    kernels.box_collisions(slots, ego.row, table.z, table.u, table.length, table.width, hit)
    surface = np.ones(n, np.uint8)
    kernels.map_lookup(raster.codes, raster.origin, raster.resolution, raster.pitch, ego.z, slots, surface)
    return hit, surface == 0
