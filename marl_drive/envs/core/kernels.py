"""Compiled loops for the per-step observation geometry.

With a handful of egos and a few dozen vehicles, each numpy call costs more in dispatch
than in arithmetic, and a neighbour or waypoint query needs dozens of them. These kernels
do the same work in one compiled call each (numba, cached on disk after the first run).
They are plain loops over egos and vehicles, fed and returning numpy arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...constants import CHANGE_LEFT, CHANGE_RIGHT, SLOW_DOWN  # lane action codes
from .events import COLLISION, LOST, MAX_STEPS, NOT_MOVING, OFF_ROAD, OFF_ROUTE, REACHED_GOAL, WRONG_WAY


@njit(cache=True, nogil=True)
def neighbors(ego_z, ego_u, ego_row, live, z, u, speed, length, width, k, radius, feats, mask):
    """Fill feats (n, k, 6) / mask (n, k) with the k nearest vehicles of each live ego.

    feats rows: x, y in the ego frame, relative heading, speed, length, width.
    """
    m = z.shape[0]
    r2 = radius * radius
    best_d = np.empty(k)
    best_j = np.empty(k, np.int64)
    for a in live:
        ez = ego_z[a]
        found = 0  # insertion into the sorted k best: cheaper than sorting all m vehicles
        for j in range(m):
            if j == ego_row[a]:
                continue
            d = z[j] - ez
            dist = d.real * d.real + d.imag * d.imag
            if dist > r2 or (found == k and dist >= best_d[k - 1]):
                continue
            pos = found if found < k else k - 1
            while pos > 0 and best_d[pos - 1] > dist:  # shift farther ones back (the k-th drops)
                best_d[pos], best_j[pos] = best_d[pos - 1], best_j[pos - 1]
                pos -= 1
            best_d[pos], best_j[pos] = dist, j
            found = min(found + 1, k)
        to_ego = ego_u[a].conjugate()
        for slot in range(found):
            j = best_j[slot]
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
def vehicle_frames(front, angle, half_length, z, u, heading):
    """From SUMO's readings (front bumper x + iy, compass angle in degrees) to box centres
    z, unit headings u and yaw (radians, counter-clockwise from +x, in [-pi, pi))."""
    for j in range(front.size):
        h = np.radians((270.0 - angle[j]) % 360.0 - 180.0)
        heading[j] = h
        u[j] = complex(np.cos(h), np.sin(h))
        z[j] = front[j] - half_length[j] * u[j]


@njit(cache=True, nogil=True)
def waypoints(points, n_points, spacing, ego_z, ego_u, tracks, progress, live, path_of, feats, mask):
    """Fill feats (n, 3, L, 5) / mask (n, 3, L) with the next L route points of each live ego
    on the tracks of its left, current and right lane (path fields: x, y, ux, uy, width,
    speed, n_lanes). Slot a's route is path row path_of[a].

    feats rows: x, y in the ego frame, relative heading, lane width, speed limit.
    """
    n_wp = feats.shape[2]
    for a in live:
        r = path_of[a]
        first = int(np.ceil(progress[a] / spacing))
        to_ego = ego_u[a].conjugate()
        for side in range(3):  # left, current, right
            track = tracks[a, side]
            if track < 0:
                continue
            for w in range(n_wp):
                i = first + w
                if i >= n_points[r]:
                    break
                p = points[r, track, i]
                rel = (complex(p[0], p[1]) - ego_z[a]) * to_ego
                h = complex(p[2], p[3]) * to_ego
                feats[a, side, w, 0] = rel.real
                feats[a, side, w, 1] = rel.imag
                feats[a, side, w, 2] = np.arctan2(h.imag, h.real)
                feats[a, side, w, 3] = p[4]
                feats[a, side, w, 4] = p[5]
                mask[a, side, w] = 1


@njit(cache=True, nogil=True)
def update_egos(
    live,
    path_of,
    rows,
    t_z,
    t_u,
    t_heading,
    t_speed,
    t_length,
    lane_row,
    lane_index_in,
    lane_pos,
    lateral_in,
    route_index,
    accel_in,
    lane_speed,
    lane_internal,
    lane_edge,
    lane_junction_offset,
    lane_chain_length,
    on_route,
    offsets,
    edge_len,
    track_of,
    goal_progress,
    has_goal,
    points,
    n_points,
    spacing,
    dt,
    init,
    now,
    given_progress,
    not_moving_distance,
    not_moving_seconds,
    z,
    u,
    heading,
    speed,
    accel,
    yaw_rate,
    lane_index,
    tracks,
    lateral,
    speed_limit,
    progress,
    distance_to_goal,
    anchor_z,
    anchor_t,
    events,
):
    """Update the state of the egos present in SUMO (slots `live`; SUMO readings in the
    same order) and flag their geometric events: off_road, off_route, wrong_way,
    not_moving and reached_goal (by route progress). `init` and `given_progress` are per
    slot: init[a] = a first reading (no yaw rate yet); with given_progress[a], progress[a]
    already holds the route progress (free-moving vehicles, see project_progress).
    tracks[a] = the route tracks (see roadmap) through the lanes left of, at and right of
    the ego (-1: no such lane); on a junction an ego keeps the tracks it came with. The
    route arrays (offsets, edge_len, track_of, on_route, points, n_points) are indexed by
    path row path_of[a], so any batch of controlled vehicles can share a route library."""
    last_edge = edge_len.shape[1] - 1
    max_track_lanes = track_of.shape[2]
    for j in range(live.size):
        a = live[j]
        r = rows[a]
        pr = path_of[a]
        lr = lane_row[j]  # -1: off the road (the map's last row stands for it)
        new_u = t_u[r]
        if init[a]:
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
        if given_progress[a]:
            p = progress[a]
            ri = max(0, min(np.searchsorted(offsets[pr], p, side="right") - 1, last_edge))
        else:
            ri = max(0, min(route_index[j], last_edge))
            p = offsets[pr, ri] + lane_pos[j]
            if internal:  # on a junction: its chain of lanes scaled onto the route's gap (so that
                # every connection between two route edges spans the same route metres)
                start = offsets[pr, ri] + edge_len[pr, ri]
                gap = offsets[pr, ri + 1] - start
                along = lane_junction_offset[lr] + lane_pos[j]
                chain = lane_chain_length[lr]
                p = min(start + (along * gap / chain if chain > gap else along), offsets[pr, ri + 1])
            progress[a] = p
        k = lane_index_in[j]
        if lr >= 0 and not internal and 0 <= k < max_track_lanes and track_of[pr, ri, k] >= 0:
            tracks[a, 0] = track_of[pr, ri, k + 1] if k + 1 < max_track_lanes else -1
            tracks[a, 1] = track_of[pr, ri, k]
            tracks[a, 2] = track_of[pr, ri, k - 1] if k >= 1 else -1
        distance_to_goal[a] = max(goal_progress[a] - p, 0.0)
        events[a, OFF_ROAD] = lr < 0
        events[a, OFF_ROUTE] = lr >= 0 and not internal and not on_route[pr, lane_edge[lr]]
        if lr >= 0 and not internal:  # the lane direction at the centre of the vehicle's box
            i = min(max(int(round((p - 0.5 * t_length[r]) / spacing)), 0), n_points[pr] - 1)
            pt = points[pr, tracks[a, 1], i]
            events[a, WRONG_WAY] = pt[2] * new_u.real + pt[3] * new_u.imag < 0.0
        if abs(z[a] - anchor_z[a]) > not_moving_distance:
            anchor_z[a] = z[a]
            anchor_t[a] = now
        events[a, NOT_MOVING] = now - anchor_t[a] >= not_moving_seconds
        events[a, REACHED_GOAL] = has_goal[a] and p >= goal_progress[a]


@njit(cache=True, nogil=True)
def settle(
    active,
    present,
    collided,
    arrived,
    lost,
    time_up,
    scene,
    terminating,
    truncating,
    event_weights,
    progress_weight,
    speeding_weight,
    path_length,
    path_of,
    speed,
    speed_limit,
    dt,
    progress,
    prev_progress,
    distance_to_goal,
    events,
    delta,
    reward,
    terminated,
    truncated,
    alive,
):
    """The end of a step in one pass over the slots: the events SUMO reported (collided,
    arrived: the metres driven in the step, at the last speed, up to the route's end; lost:
    gone without either, or `lost` set; the scene's time limit), the built-in reward (event
    weights + progress_weight * metres gained, into `delta`, + speeding_weight * metres driven
    above the speed limit), terminated / truncated (never
    both) and `alive` cleared for the egos that finished. Slots not `active` get no events, reward or dones. Returns how
    many egos finished."""
    n_events = events.shape[1]
    finished = 0
    for a in range(active.size):
        if not active[a]:
            for e in range(n_events):
                events[a, e] = False
            delta[a] = 0.0
            reward[a] = 0.0
            terminated[a] = False
            truncated[a] = False
            continue
        if arrived[a]:  # SUMO removed it at the end of its route
            progress[a] = min(progress[a] + speed[a] * dt, path_length[path_of[a]])
            distance_to_goal[a] = 0.0
            events[a, REACHED_GOAL] = True
        events[a, COLLISION] = collided[a]
        events[a, LOST] = (not present[a] and not arrived[a] and not collided[a]) or lost[a]
        events[a, MAX_STEPS] = time_up[scene[a]]
        term = False
        trunc = False
        r = 0.0
        for e in range(n_events):
            if events[a, e] and e != MAX_STEPS:
                r += event_weights[e]
                if terminating[e]:
                    term = True
                elif truncating[e]:
                    trunc = True
        if events[a, MAX_STEPS] and not (term or trunc):  # timed out: an ego that ended otherwise on this step did not
            r += event_weights[MAX_STEPS]
            if terminating[MAX_STEPS]:
                term = True
            else:
                trunc = True
        d = progress[a] - prev_progress[a]
        delta[a] = d
        over = speed[a] - speed_limit[a]
        if over > 0.0 and speed_limit[a] > 0.0:
            r += speeding_weight * over * dt
        reward[a] = r + progress_weight * d
        terminated[a] = term
        truncated[a] = trunc and not term
        if term or trunc:
            alive[a] = False
            finished += 1
    return finished


@njit(cache=True, nogil=True)
def lane_actions_valid(actions, n_actions):
    """Whether every integer in `actions` is an action index, 0 to n_actions - 1."""
    for a in range(actions.size):  # noqa: SIM110 - a loop numba compiles
        if not 0 <= actions[a] < n_actions:
            return False
    return True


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
        if act == CHANGE_LEFT or act == CHANGE_RIGHT:  # noqa: SIM109 - numba kernel: two scalar compares, no tuple
            change_slots[nc] = a
            directions[nc] = 1 if act == CHANGE_LEFT else -1
            nc += 1
    return speed_slots[:ns], targets[:ns], change_slots[:nc], directions[:nc]


@njit(cache=True, nogil=True)
def ego_features(
    z, heading, speed, accel, yaw_rate, lane_index, lateral, speed_limit, progress, distance_to_goal, steering, out
):
    """out (n, 12): the `ego` observation rows (see observations.EGO_FIELDS)."""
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
        out[a, 11] = steering[a]


@njit(cache=True, nogil=True)
def bicycle_step(
    active,
    throttle,
    brake,
    steer_cmd,
    steer_is_rate,
    z,
    heading,
    speed,
    steer,
    wheelbase,
    max_steer,
    max_steer_rate,
    accel,
    decel,
    max_speed,
    dt,
):
    """Advance the kinematic bicycle model of the active egos by dt (state arrays in place).

    The reference point is the box centre, half-way between the axles; steer_cmd is a
    steering position in [-1, 1] (times max_steer) or, with steer_is_rate, a steering rate.
    """
    for a in range(z.size):
        if not active[a]:
            continue
        if steer_is_rate:
            rate = min(max(steer_cmd[a], -max_steer_rate[a]), max_steer_rate[a])
            steer[a] = min(max(steer[a] + rate * dt, -max_steer[a]), max_steer[a])
        else:
            steer[a] = min(max(steer_cmd[a], -1.0), 1.0) * max_steer[a]
        v = speed[a] + (throttle[a] * accel[a] - brake[a] * decel[a]) * dt
        v = min(max(v, 0.0), max_speed[a])
        slip = np.arctan(0.5 * np.tan(steer[a]))  # rear axle half a wheelbase behind the centre
        mean_v = 0.5 * (speed[a] + v)
        direction = heading[a] + slip
        z[a] += mean_v * dt * complex(np.cos(direction), np.sin(direction))
        heading[a] += mean_v / (0.5 * wheelbase[a]) * np.sin(slip) * dt
        speed[a] = v


@njit(cache=True, nogil=True)
def project_progress(points, n_points, spacing, ego_z, live, path_of, progress, window):
    """Route progress of free-moving egos: the nearest route path point (any lane) within
    `window` points of the previous progress, refined along the path segment."""
    max_lanes = points.shape[1]
    for a in live:
        r = path_of[a]
        centre = int(round(progress[a] / spacing))
        lo = max(centre - window, 0)
        hi = min(centre + window, n_points[r] - 1)
        best, best_i, best_k = np.inf, centre, 0
        for k in range(max_lanes):
            for i in range(lo, hi + 1):
                p = points[r, k, i]
                d = (p[0] - ego_z[a].real) ** 2 + (p[1] - ego_z[a].imag) ** 2
                if d < best:
                    best, best_i, best_k = d, i, k
        p = points[r, best_k, best_i]
        along = (ego_z[a].real - p[0]) * p[2] + (ego_z[a].imag - p[1]) * p[3]
        progress[a] = max(0.0, min(best_i * spacing + along, (n_points[r] - 1) * spacing))


@njit(cache=True, nogil=True)
def _separated(c1, u1, hl1, hw1, c2, u2, hl2, hw2):
    """True if two oriented boxes (centre, unit heading, half length, half width) have a
    separating axis among their four edge normals."""
    d = c2 - c1
    for axis in (u1, u1 * 1j, u2, u2 * 1j):
        ax, ay = axis.real, axis.imag
        r1 = hl1 * abs(u1.real * ax + u1.imag * ay) + hw1 * abs(-u1.imag * ax + u1.real * ay)
        r2 = hl2 * abs(u2.real * ax + u2.imag * ay) + hw2 * abs(-u2.imag * ax + u2.real * ay)
        if abs(d.real * ax + d.imag * ay) > r1 + r2:
            return True
    return False


@njit(cache=True, nogil=True)
def box_collisions(live, ego_row, z, u, length, width, hit):
    """hit[a] = the box of live ego a overlaps any other vehicle's box (table arrays)."""
    m = z.size
    for a in live:
        r = ego_row[a]
        reach = length[r]
        for j in range(m):
            if j == r:
                continue
            d = z[j] - z[r]
            lim = 0.5 * (reach + length[j]) + 0.5 * (width[r] + width[j])
            if d.real * d.real + d.imag * d.imag > lim * lim:
                continue
            if not _separated(z[r], u[r], 0.5 * length[r], 0.5 * width[r], z[j], u[j], 0.5 * length[j], 0.5 * width[j]):
                hit[a] = True
                break


@njit(cache=True, nogil=True)
def _map_code(codes, origin, resolution, pitch, p):
    """The static map code at world point p (0 outside the map). Scenes are copies of the
    map every `pitch` metres along x, so x is taken modulo `pitch` (inf: one scene)."""
    dx = p.real - origin.real
    if pitch < np.inf:
        dx -= pitch * np.floor(dx / pitch)
    col = int(np.floor(dx / resolution))
    row = int(np.floor((origin.imag - p.imag) / resolution))
    h, w = codes.shape
    return codes[row, col] if 0 <= row < h and 0 <= col < w else 0


@njit(cache=True, nogil=True)
def map_lookup(codes, origin, resolution, pitch, z, live, out):
    """out[a] = the static map code under the centre of ego a (0 when outside the map)."""
    for a in live:
        out[a] = _map_code(codes, origin, resolution, pitch, z[a])


@njit(cache=True, nogil=True)
def _paint_box(img, colour, cz, cu, hl, hw, ez, eu_conj, res, size):
    """Fill the cells of an ego-aligned image covered by an oriented box."""
    half = 0.5 * size
    rel = (cz - ez) * eu_conj  # box centre in the ego frame (x forward, y left)
    ru = cu * eu_conj
    extent = hl + hw
    r0 = max(int(half - (rel.real + extent) / res), 0)
    r1 = min(int(half - (rel.real - extent) / res) + 1, size)
    c0 = max(int(half - (rel.imag + extent) / res), 0)
    c1 = min(int(half - (rel.imag - extent) / res) + 1, size)
    for i in range(r0, r1):
        fx = (half - i - 0.5) * res
        for j in range(c0, c1):
            fy = (half - j - 0.5) * res
            dx, dy = fx - rel.real, fy - rel.imag
            if abs(dx * ru.real + dy * ru.imag) <= hl and abs(-dx * ru.imag + dy * ru.real) <= hw:
                for ch in range(img.shape[2]):
                    img[i, j, ch] = colour[ch]


@njit(cache=True, nogil=True)
def occupancy(codes, origin, map_res, pitch, ego_z, ego_u, ego_row, live, z, u, length, width, res, occ, drivable):
    """Ego-centred, ego-aligned grids (ego heading up): vehicles occ (n, S, S, 1) and
    drivable area (n, S, S, 1), cells of `res` metres."""
    size = occ.shape[1]
    one = np.ones(1, np.uint8)
    reach = 0.75 * size * res + 10.0
    for a in live:
        eu_conj = ego_u[a].conjugate()
        for i in range(size):
            fx = (0.5 * size - i - 0.5) * res
            for j in range(size):
                fy = (0.5 * size - j - 0.5) * res
                p = ego_z[a] + complex(fx, fy) * ego_u[a]
                if _map_code(codes, origin, map_res, pitch, p) > 0:
                    drivable[a, i, j, 0] = 1
        for k in range(z.size):
            if abs(z[k] - ego_z[a]) > reach:
                continue
            _paint_box(occ[a], one, z[k], u[k], 0.5 * length[k], 0.5 * width[k], ego_z[a], eu_conj, res, size)


@njit(cache=True, nogil=True)
def top_down(
    palette,
    codes,
    origin,
    map_res,
    pitch,
    ego_z,
    ego_u,
    ego_row,
    live,
    z,
    u,
    length,
    width,
    is_ego,
    points,
    n_points,
    spacing,
    tracks,
    progress,
    path_of,
    res,
    img,
):
    """Ego-centred, ego-aligned RGB images (n, S, S, 3): map, the ego's route, vehicles.

    palette rows: 0 off-road, 1 road, 2 lane marking, 3 route, 4 this ego, 5 other egos,
    6 background vehicles.
    """
    size = img.shape[1]
    reach = 0.75 * size * res + 10.0
    for a in live:
        eu = ego_u[a]
        eu_conj = eu.conjugate()
        for i in range(size):
            fx = (0.5 * size - i - 0.5) * res
            for j in range(size):
                fy = (0.5 * size - j - 0.5) * res
                p = ego_z[a] + complex(fx, fy) * eu
                code = _map_code(codes, origin, map_res, pitch, p)
                for ch in range(3):
                    img[a, i, j, ch] = palette[code, ch]
        # the route along the ego's lane, drawn from a little behind to past the image edge
        lane = tracks[a, 1]
        pr = path_of[a]
        first = max(int(progress[a] / spacing) - 2, 0)
        last = min(first + int(reach / spacing) + 2, n_points[pr] - 1)
        steps = max(int(spacing / (0.5 * res)), 1)
        for i in range(first, last):
            p0 = points[pr, lane, i]
            p1 = points[pr, lane, i + 1]
            for s in range(steps):
                t = s / steps
                q = complex(p0[0] + t * (p1[0] - p0[0]), p0[1] + t * (p1[1] - p0[1]))
                rel = (q - ego_z[a]) * eu_conj
                r = int(0.5 * size - rel.real / res)
                c = int(0.5 * size - rel.imag / res)
                if 0 <= r < size and 0 <= c < size:
                    for ch in range(3):
                        img[a, r, c, ch] = palette[3, ch]
        for k in range(z.size):
            if abs(z[k] - ego_z[a]) > reach:
                continue
            colour = palette[4] if k == ego_row[a] else (palette[5] if is_ego[k] else palette[6])
            _paint_box(img[a], colour, z[k], u[k], 0.5 * length[k], 0.5 * width[k], ego_z[a], eu_conj, res, size)


@njit(cache=True, nogil=True)
def _segment_distance(p, a, b):
    """Distance from point p to the segment a-b (complex numbers)."""
    d = b - a
    den = d.real * d.real + d.imag * d.imag
    t = 0.0 if den == 0.0 else ((p - a).real * d.real + (p - a).imag * d.imag) / den
    t = min(max(t, 0.0), 1.0)
    return abs(p - (a + t * d))


@njit(cache=True, nogil=True)
def zones(z, centre, radius, margin, vertices, first_vertex, inner, outer):
    """Bubble membership of every vehicle: inner[b, j] = vehicle j is in bubble b, outer[b, j]
    = in the bubble or within its airlock margin. A bubble is a circle (radius[b] > 0 around
    centre[b]), a polygon (radius[b] == 0: vertices[first_vertex[b]:first_vertex[b + 1]]) or
    switched off (radius[b] < 0, e.g. an ego-following bubble whose ego is gone)."""
    for b in range(centre.size):
        if radius[b] < 0.0:
            continue
        if radius[b] > 0.0:
            r_in = radius[b]
            r_out = radius[b] + margin[b]
            for j in range(z.size):
                d = abs(z[j] - centre[b])
                inner[b, j] = d <= r_in
                outer[b, j] = d <= r_out
            continue
        v0, v1 = first_vertex[b], first_vertex[b + 1]
        for j in range(z.size):
            p = z[j]
            inside = False
            near = np.inf
            k = v1 - 1
            for i in range(v0, v1):  # ray crossing, and the distance to the nearest edge
                a, c = vertices[k], vertices[i]
                if (c.imag > p.imag) != (a.imag > p.imag):
                    x = c.real + (p.imag - c.imag) * (a.real - c.real) / (a.imag - c.imag)
                    if p.real < x:
                        inside = not inside
                near = min(near, _segment_distance(p, a, c))
                k = i
            inner[b, j] = inside
            outer[b, j] = inside or near <= margin[b]
