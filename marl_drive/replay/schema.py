"""The recording format: names, codes and version (docs/recording.md is its description).

One `.npz` file per episode (per scene when the env holds several): a JSON `meta` entry,
the static map (`map_*`), the scene's routes (`route_*`), per-frame vehicle columns
(`veh_*`, ragged: frame t's rows are `veh_offsets[t]:veh_offsets[t + 1]`), traffic-light
states (`tl_state`) and per-ego arrays (`ego_*`, shape (frames, n_agents, ...)).
"""

from __future__ import annotations

from ..constants import EVENTS

FORMAT = "marl_drive.replay"
VERSION = 1
SUFFIX = ".npz"

# vehicle kinds (`veh_kind`)
BACKGROUND, EGO, SOCIAL, BUBBLE = 0, 1, 2, 3
KINDS = ("background", "ego", "social", "bubble")  # social: driven by a zoo agent; bubble: observed by one

MAP_FIELDS = (
    "map_bounds",
    "map_lane_offsets",
    "map_lane_xy",
    "map_lane_width",
    "map_lane_internal",
    "map_junction_offsets",
    "map_junction_xy",
    "map_tl_xy",
    "map_tl_heading",
    "map_tl_link",
    "map_tl_tls",
)
ROUTE_FIELDS = ("route_offsets", "route_xy")
VEHICLE_FIELDS = (
    "veh_x",
    "veh_y",
    "veh_heading",
    "veh_length",
    "veh_width",
    "veh_speed",
    "veh_kind",
    "veh_slot",
    "veh_id",
)
EGO_FIELDS = (
    "ego_action",
    "ego_reward",
    "ego_events",
    "ego_active",
    "ego_alive",
    "ego_terminated",
    "ego_truncated",
    "ego_progress",
    "ego_speed",
    "ego_route",
)
FRAME_FIELDS = ("time", "veh_offsets", "tl_state")
FIELDS = ("meta", "vehicle_ids", *MAP_FIELDS, *ROUTE_FIELDS, *FRAME_FIELDS, *VEHICLE_FIELDS, *EGO_FIELDS)

# an ego's outcome: the first of these events on the step it finished
OUTCOME_EVENTS = tuple(EVENTS)
UNFINISHED = "unfinished"  # the recording ended before the ego did (a reset or close mid-episode)
