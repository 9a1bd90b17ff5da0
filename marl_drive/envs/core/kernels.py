"""Compiled loops for the per-step observation geometry.

With a handful of egos and a few dozen vehicles, each numpy call costs more in dispatch
than in arithmetic, and a neighbour or waypoint query needs dozens of them. These kernels
do the same work in one compiled call each (numba, cached on disk after the first run).
They are plain loops over egos and vehicles, fed and returning numpy arrays.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .events import NOT_MOVING, OFF_ROAD, OFF_ROUTE, REACHED_GOAL, WRONG_WAY

SLOW_DOWN, CHANGE_LEFT, CHANGE_RIGHT = 1, 2, 3  # lane action codes (see actions.LANE_ACTIONS)


@njit(cache=True, nogil=True)
def neighbors(ego_z, ego_u, ego_row, live, z, u, speed, length, width, k, radius, feats, mask):
    """Fill feats (n, k, 6) / mask (n, k) with the k nearest vehicles of each live ego.

    feats rows: x, y in the ego frame, relative heading, speed, length, width.
    """
    m = z.shape[0]
    r2 = radius * radius
    dist = np.empty(m)
    for a in live:
        ez = ego_z[a]
        for j in range(m):
            d = z[j] - ez
            dist[j] = d.real * d.real + d.imag * d.imag
        dist[ego_row[a]] = np.inf
        order = np.argsort(dist)
        to_ego = ego_u[a].conjugate()
        for slot in range(min(k, m - 1)):
            j = order[slot]
            if dist[j] > r2:
                break
            rel = (z[j] - ez) * to_ego
            h = u[j] * to_ego
            feats[a, slot, 0] = rel.real
            feats[a, slot, 1] = rel.imag
            feats[a, slot, 2] = np.arctan2(h.imag, h.real)
            feats[a, slot, 3] = speed[j]
            feats[a, slot, 4] = length[j]
            feats[a, slot, 5] = width[j]
            mask[a, slot] = 1


@njit(cache=True, nogil=True)
def waypoints(points, n_points, spacing, ego_z, ego_u, lane_index, progress, live, feats, mask):
    """Fill feats (n, 3, L, 5) / mask (n, 3, L) with the next L route points of each live ego
    on its left, current and right lane (path fields: x, y, ux, uy, width, speed, n_lanes).

    feats rows: x, y in the ego frame, relative heading, lane width, speed limit.
    """
    max_lanes = points.shape[1]
    n_wp = feats.shape[2]
    for a in live:
        first = int(np.ceil(progress[a] / spacing))
        to_ego = ego_u[a].conjugate()
        for side in range(3):
            lane = lane_index[a] + 1 - side  # left, current, right
            if lane < 0:
                continue
            sel = min(lane, max_lanes - 1)
            for w in range(n_wp):
                i = first + w
                if i >= n_points[a]:
                    break
                p = points[a, sel, i]
                if lane >= p[6]:  # this edge has no such lane
                    continue
                rel = (complex(p[0], p[1]) - ego_z[a]) * to_ego
                h = complex(p[2], p[3]) * to_ego
                feats[a, side, w, 0] = rel.real
                feats[a, side, w, 1] = rel.imag
                feats[a, side, w, 2] = np.arctan2(h.imag, h.real)
                feats[a, side, w, 3] = p[4]
                feats[a, side, w, 4] = p[5]
                mask[a, side, w] = 1


@njit(cache=True, nogil=True)
def update_egos(live, rows, t_z, t_u, t_heading, t_speed,
                lane_row, lane_index_in, lane_pos, lateral_in, route_index, accel_in,
                lane_speed, lane_internal, lane_edge, on_route, offsets, edge_len,
                goal_progress, has_goal, points, n_points, spacing, dt, init, now,
                not_moving_distance, not_moving_seconds,
                z, u, heading, speed, accel, yaw_rate, lane_index, lateral, speed_limit, progress,
                distance_to_goal, anchor_z, anchor_t, events):
    """Update the state of the egos present in SUMO (slots `live`; SUMO readings in the
    same order) and flag their geometric events: off_road, off_route, wrong_way,
    not_moving and reached_goal (by route progress)."""
    max_lanes = points.shape[1]
    last_edge = edge_len.shape[1] - 1
    for j in range(live.size):
        a = live[j]
        r = rows[a]
        lr = lane_row[j]  # -1: off the road (the map's last row stands for it)
        new_u = t_u[r]
        if init:
            yaw_rate[a] = 0.0
        else:
            turn = new_u * u[a].conjugate()
            yaw_rate[a] = np.arctan2(turn.imag, turn.real) / dt
        z[a] = t_z[r]
        u[a] = new_u
        heading[a] = t_heading[r]
        speed[a] = t_speed[r]
        accel[a] = accel_in[j]
        lane_index[a] = lane_index_in[j]
        lateral[a] = lateral_in[j]
        speed_limit[a] = lane_speed[lr]
        internal = lane_internal[lr]
        ri = max(0, min(route_index[j], last_edge))
        p = offsets[a, ri] + lane_pos[j]
        if internal:  # on a junction: past the end of route edge ri, not beyond the next one
            p = min(p + edge_len[a, ri], offsets[a, ri + 1])
        progress[a] = p
        distance_to_goal[a] = max(goal_progress[a] - p, 0.0)
        events[a, OFF_ROAD] = lr < 0
        events[a, OFF_ROUTE] = lr >= 0 and not internal and not on_route[a, lane_edge[lr]]
        if lr >= 0 and not internal:
            i = min(int(np.ceil(p / spacing)), n_points[a] - 1)
            pt = points[a, min(lane_index[a], max_lanes - 1), i]
            events[a, WRONG_WAY] = pt[2] * new_u.real + pt[3] * new_u.imag < 0.0
        if abs(z[a] - anchor_z[a]) > not_moving_distance:
            anchor_z[a] = z[a]
            anchor_t[a] = now
        events[a, NOT_MOVING] = now - anchor_t[a] >= not_moving_seconds
        events[a, REACHED_GOAL] = has_goal[a] and p >= goal_progress[a]


@njit(cache=True, nogil=True)
def lane_commands(actions, active, speed, speed_limit, slow_down_delta, commanded):
    """Speed targets of lane actions; returns (slots whose target changed, their targets,
    slots that asked for a lane change, +1 left / -1 right). Updates `commanded`."""
    n = actions.size
    speed_slots = np.empty(n, np.int64)
    targets = np.empty(n)
    change_slots = np.empty(n, np.int64)
    directions = np.empty(n, np.int64)
    ns = nc = 0
    for a in range(n):
        if not active[a]:
            continue
        act = actions[a]
        target = max(speed[a] - slow_down_delta, 0.0) if act == SLOW_DOWN else speed_limit[a]
        if not abs(target - commanded[a]) < 1e-3:  # also true when commanded is NaN
            commanded[a] = target
            speed_slots[ns] = a
            targets[ns] = target
            ns += 1
        if act == CHANGE_LEFT or act == CHANGE_RIGHT:
            change_slots[nc] = a
            directions[nc] = 1 if act == CHANGE_LEFT else -1
            nc += 1
    return speed_slots[:ns], targets[:ns], change_slots[:nc], directions[:nc]


@njit(cache=True, nogil=True)
def ego_features(z, heading, speed, accel, yaw_rate, lane_index, lateral, speed_limit, progress,
                 distance_to_goal, out):
    """out (n, 11): the `ego` observation rows (see observations.EGO_FIELDS)."""
    for a in range(z.size):
        out[a, 0] = z[a].real
        out[a, 1] = z[a].imag
        out[a, 2] = heading[a]
        out[a, 3] = speed[a]
        out[a, 4] = accel[a]
        out[a, 5] = yaw_rate[a]
        out[a, 6] = lane_index[a]
        out[a, 7] = lateral[a]
        out[a, 8] = speed_limit[a]
        out[a, 9] = progress[a]
        out[a, 10] = distance_to_goal[a]
