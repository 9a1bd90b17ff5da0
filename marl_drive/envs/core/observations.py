"""Observation builders: pure functions from the vehicle table and ego state to arrays.

Every builder returns arrays with a leading `n_agents` axis; `spaces()` gives the matching
gymnasium spaces for one agent. Relative quantities are in the ego's frame (x forward,
y to the left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces as gs

# the layouts live in marl_drive.constants (the zoo reads them there); re-exported here
from ...constants import (  # noqa: F401
    EGO_FIELDS,
    EVENTS,
    IMAGE_KINDS,
    JUNCTION_FOE_FIELDS,
    NEIGHBOR_FIELDS,
    SIGNAL_FIELDS,
    WAYPOINT_FIELDS,
    WAYPOINT_LANES,
)
from . import kernels
from .roadmap import RoutePaths


def needs_raster(kinds, dynamic: bool) -> bool:
    """Whether vehicles observing `kinds` (and moved by the bicycle model when `dynamic`, whose
    off-road test reads the map) need the static map raster."""
    return dynamic or bool(set(IMAGE_KINDS) & set(kinds))


@dataclass
class EgoState:
    """Per-slot ego state (n_agents,) arrays; slots of finished egos keep their last values."""

    z: np.ndarray  # complex centre x + iy
    u: np.ndarray  # complex unit heading
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    lane_index: np.ndarray  # int
    lateral: np.ndarray
    speed_limit: np.ndarray
    progress: np.ndarray  # route metres from the route start
    distance_to_goal: np.ndarray
    row: np.ndarray  # int: row in the vehicle table, -1 when not in SUMO
    steering: np.ndarray  # front-wheel angle, radians (0 for SUMO-driven egos)
    tracks: np.ndarray  # (n, 3) int: route tracks left of, at and right of the ego, -1 none
    signal: np.ndarray  # (n, len(SIGNAL_FIELDS)) float32: the next traffic light (read only when observed)
    # (n, K, len(JUNCTION_FOE_FIELDS)) float32 and (n, K) int8: the junction foes (read only when observed)
    foes: np.ndarray
    foe_mask: np.ndarray
    # (n,) float: the share of the episode's time limit still ahead, 1 at the start, 0 at the
    # limit (the `time_left` observation; vehicles with no limit of their own keep 1)
    time_left: np.ndarray

    @classmethod
    def zeros(cls, n: int, n_foes: int = 0) -> EgoState:
        z = lambda: np.zeros(n)  # noqa: E731
        return cls(
            np.zeros(n, complex),
            np.ones(n, complex),
            z(),
            z(),
            z(),
            z(),
            np.zeros(n, np.int64),
            z(),
            z(),
            z(),
            z(),
            np.full(n, -1, np.int64),
            z(),
            np.tile(np.array([-1, 0, -1]), (n, 1)),
            np.zeros((n, len(SIGNAL_FIELDS)), np.float32),
            np.zeros((n, n_foes, len(JUNCTION_FOE_FIELDS)), np.float32),
            np.zeros((n, n_foes), np.int8),
            np.ones(n),
        )

    @property
    def xy(self) -> np.ndarray:
        return np.column_stack((self.z.real, self.z.imag))


def spaces(
    kinds, n_neighbors: int, n_waypoints: int, occupancy_size: int = 64, rgb_size: int = 64, n_foes: int = 4
) -> gs.Dict:
    """The observation space of one agent for the selected observation kinds."""
    inf = np.float32(np.inf)
    box = lambda *shape: gs.Box(-inf, inf, shape, np.float32)  # noqa: E731
    grid = lambda: gs.Box(0, 1, (occupancy_size, occupancy_size, 1), np.uint8)  # noqa: E731
    table = {
        "ego": lambda: box(len(EGO_FIELDS)),
        "neighbors": lambda: gs.Dict(
            {"features": box(n_neighbors, len(NEIGHBOR_FIELDS)), "mask": gs.MultiBinary(n_neighbors)}
        ),
        "waypoints": lambda: gs.Dict(
            {
                "features": box(len(WAYPOINT_LANES), n_waypoints, len(WAYPOINT_FIELDS)),
                "mask": gs.MultiBinary((len(WAYPOINT_LANES), n_waypoints)),
            }
        ),
        "events": lambda: gs.MultiBinary(len(EVENTS)),
        "signals": lambda: box(len(SIGNAL_FIELDS)),
        "time_left": lambda: gs.Box(np.float32(0), np.float32(1), (1,), np.float32),
        "junction_foes": lambda: gs.Dict(
            {"features": box(n_foes, len(JUNCTION_FOE_FIELDS)), "mask": gs.MultiBinary(n_foes)}
        ),
        "occupancy_grid": grid,
        "drivable_area": grid,
        "top_down_rgb": lambda: gs.Box(0, 255, (rgb_size, rgb_size, 3), np.uint8),
    }
    return gs.Dict({k: table[k]() for k in kinds})


def ego_features(ego: EgoState) -> np.ndarray:
    """(n, len(EGO_FIELDS)) float32."""
    out = np.empty((len(ego.z), len(EGO_FIELDS)), np.float32)
    kernels.ego_features(
        ego.z,
        ego.heading,
        ego.speed,
        ego.accel,
        ego.yaw_rate,
        ego.lane_index,
        ego.lateral,
        ego.speed_limit,
        ego.progress,
        ego.distance_to_goal,
        ego.steering,
        out,
    )
    return out


def neighbor_features(ego: EgoState, live: np.ndarray, table, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """K nearest vehicles within `radius` of each live ego: features (n, K, 6), mask (n, K).

    `live` holds the slots of the egos present in the table; other slots stay zero.
    """
    n = len(ego.z)
    feats = np.zeros((n, k, len(NEIGHBOR_FIELDS)), np.float32)
    mask = np.zeros((n, k), np.int8)
    if live.size and len(table.z) > 1:
        kernels.neighbors(
            ego.z,
            ego.u,
            ego.row,
            live,
            table.z,
            table.u,
            table.speed,
            table.length,
            table.width,
            k,
            radius,
            feats,
            mask,
        )
    return feats, mask


def waypoint_features(
    paths: RoutePaths, ego: EgoState, live: np.ndarray, n_waypoints: int, path_of: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Next L points on the left, current and right lane paths: (n, 3, L, 5), mask (n, 3, L).

    `path_of[a]` is the row of slot a's route in `paths` (default: row a)."""
    n = len(ego.z)
    path_of = np.arange(n) if path_of is None else path_of
    feats = np.zeros((n, len(WAYPOINT_LANES), n_waypoints, len(WAYPOINT_FIELDS)), np.float32)
    mask = np.zeros((n, len(WAYPOINT_LANES), n_waypoints), np.int8)
    if live.size:
        kernels.waypoints(
            paths.points,
            paths.n_points,
            paths.spacing,
            ego.z,
            ego.u,
            ego.tracks,
            ego.progress,
            live,
            path_of,
            feats,
            mask,
        )
    return feats, mask


def grid_features(
    raster, ego: EgoState, live: np.ndarray, table, size: int, resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-centred, ego-aligned (heading up) vehicle occupancy and drivable area grids,
    each (n, size, size, 1) uint8 in {0, 1}."""
    n = len(ego.z)
    occ = np.zeros((n, size, size, 1), np.uint8)
    drivable = np.zeros((n, size, size, 1), np.uint8)
    if live.size:
        kernels.occupancy(
            raster.codes,
            raster.origin,
            raster.resolution,
            raster.pitch,
            ego.z,
            ego.u,
            ego.row,
            live,
            table.z,
            table.u,
            table.length,
            table.width,
            resolution,
            occ,
            drivable,
        )
    return occ, drivable


def top_down_rgb(
    raster,
    paths: RoutePaths,
    ego: EgoState,
    live: np.ndarray,
    table,
    size: int,
    resolution: float,
    path_of: np.ndarray | None = None,
) -> np.ndarray:
    """Ego-centred, ego-aligned (heading up) images (n, size, size, 3) uint8: road, lane
    markings, the ego's route, the ego, other egos and background vehicles."""
    from .raster import PALETTE

    img = np.zeros((len(ego.z), size, size, 3), np.uint8)
    path_of = np.arange(len(ego.z)) if path_of is None else path_of
    if live.size:
        is_ego = np.zeros(len(table.z), np.bool_)
        is_ego[ego.row[live]] = True
        kernels.top_down(
            PALETTE,
            raster.codes,
            raster.origin,
            raster.resolution,
            raster.pitch,
            ego.z,
            ego.u,
            ego.row,
            live,
            table.z,
            table.u,
            table.length,
            table.width,
            is_ego,
            paths.points,
            paths.n_points,
            paths.spacing,
            ego.tracks,
            ego.progress,
            path_of,
            resolution,
            img,
        )
    return img


def observe(
    kinds,
    config,
    ego: EgoState,
    live: np.ndarray,
    table,
    events: np.ndarray,
    paths,
    raster,
    path_of: np.ndarray | None = None,
) -> dict:
    """Every observation in `kinds` for the slots of `ego` (the egos, or the vehicles social
    agents drive): `config` gives the sizes (an EnvConfig), `paths` the route paths with
    `path_of` the row of each slot's route (default: row a for slot a)."""
    c = config
    out: dict[str, np.ndarray | dict[str, np.ndarray]] = {}
    for kind in kinds:
        if kind == "ego":
            out["ego"] = ego_features(ego)
        elif kind == "neighbors":
            f, m = neighbor_features(ego, live, table, c.neighbors, c.neighbor_radius)
            out["neighbors"] = {"features": f, "mask": m}
        elif kind == "waypoints":
            f, m = waypoint_features(paths, ego, live, c.waypoints, path_of)
            out["waypoints"] = {"features": f, "mask": m}
        elif kind == "events":
            out["events"] = events.astype(np.int8)
        elif kind == "signals":
            out["signals"] = ego.signal.copy()
        elif kind == "time_left":
            out["time_left"] = ego.time_left.astype(np.float32).reshape(-1, 1)
        elif kind == "junction_foes":
            out["junction_foes"] = {"features": ego.foes.copy(), "mask": ego.foe_mask.copy()}
        elif kind in ("occupancy_grid", "drivable_area"):
            if "occupancy_grid" not in out:  # one pass makes both
                out["occupancy_grid"], out["drivable_area"] = grid_features(
                    raster, ego, live, table, c.occupancy_size, c.occupancy_resolution
                )
        elif kind == "top_down_rgb":
            out["top_down_rgb"] = top_down_rgb(raster, paths, ego, live, table, c.rgb_size, c.rgb_resolution, path_of)
    if "occupancy_grid" in out:  # the grid asked for without its pair
        for kind in set(out) - set(kinds):
            del out[kind]
    return out
