"""Outcomes of the social fleet's vehicles and the episode's counts.

SUMO's reports (arrivals, teleports, vanished vehicles and, under lane actions, collisions)
and our own tests for the vehicles we move (collisions, off-road) become events of the
fleet's slots, in an (n, len(EVENTS)) array like the egos'; they never enter the egos'
arrays. Only driven vehicles' outcomes are counted.
"""

from __future__ import annotations

import numpy as np

from .events import COLLISION, EVENTS, LOST, OFF_ROAD, REACHED_GOAL
from .observations import EgoState
from .sim import StepReport, VehicleTable
from .tracking import collisions_and_off_road

OUTCOMES = ("collision", "off_road", "reached_goal", "lost")
_OUTCOME_EVENTS = [EVENTS.index(name) for name in OUTCOMES]


def zero_stats() -> dict:
    """The counts of an episode: captured, released, driven_steps, max_driven and the OUTCOMES."""
    return {"captured": 0, "released": 0, "driven_steps": 0, "max_driven": 0, **{k: 0 for k in OUTCOMES}}


def event_names(row: np.ndarray) -> list[str]:
    """The names of the events set in one slot's (len(EVENTS),) row."""
    return [EVENTS[i] for i in np.flatnonzero(row)]


def flags(ids: list, slots: np.ndarray, vehicle_ids: set) -> np.ndarray:
    """(len(slots),) bool: which slots' vehicles (`ids[slot]`) are in `vehicle_ids` (a few ids,
    usually none)."""
    out = np.zeros(slots.size, bool)
    if vehicle_ids and slots.size:
        if len(vehicle_ids) >= slots.size:
            return np.fromiter((ids[s] in vehicle_ids for s in slots.tolist()), bool, slots.size)
        where = {ids[s]: i for i, s in enumerate(slots.tolist())}
        for vid in vehicle_ids:
            i = where.get(vid)
            if i is not None:
                out[i] = True
    return out


def sumo_outcomes(
    ids: list,
    slots: np.ndarray,
    rows: np.ndarray,
    is_driven: np.ndarray,
    report: StepReport,
    dynamic: bool,
    ev: np.ndarray,
    stats: dict,
) -> tuple[np.ndarray, np.ndarray]:
    """SUMO's reports on the tracked `slots` (`rows`: (n,) table rows, -1 where gone) into
    `ev`: arrivals (reached_goal), teleports and vanished vehicles (lost) and, for lane
    actions, SUMO's collisions; counts those of the `is_driven` (n,) slots. Returns the slots whose
    vehicles left (arrived, gone or teleported) and, for each, whether it was teleported."""
    arrived = flags(ids, slots, report.arrived)
    teleported = flags(ids, slots, report.teleported)
    gone = (rows[slots] < 0) & ~arrived
    ev[slots[arrived], REACHED_GOAL] = True
    ev[slots[gone | teleported], LOST] = True
    if not dynamic:  # vehicles we move: our own collision test (`own_outcomes`)
        ev[slots[flags(ids, slots, report.collided)], COLLISION] = True
    driven = is_driven[slots]
    stats["reached_goal"] += int((arrived & driven).sum())
    stats["lost"] += int(((gone | teleported) & driven).sum())
    left = arrived | gone | teleported
    return slots[left], teleported[left]


def own_outcomes(
    driven: np.ndarray,
    own: np.ndarray | None,
    has_goal: np.ndarray,
    ego: EgoState,
    table: VehicleTable,
    raster,
    ev: np.ndarray,
    stats: dict,
) -> np.ndarray:
    """Outcomes of the `driven` slots: collisions and off-road of `own` (the slots we move;
    None: SUMO drives or places none of them) from our own tests, into `ev`; counts them.
    Returns (n,) bool: the driven vehicles that crashed, left the road or reached their goal."""
    if own is not None and own.size:
        hit, off_road = collisions_and_off_road(own, ego, table, raster)
        ev[:, COLLISION] |= hit
        ev[own, OFF_ROAD] = off_road[own]
    goal = ev[driven, REACHED_GOAL] & has_goal[driven]
    ended = np.zeros(len(ego.z), bool)
    ended[driven] = ev[driven][:, [COLLISION, OFF_ROAD]].any(axis=1) | goal
    stats["collision"] += int(ev[driven, COLLISION].sum())
    stats["off_road"] += int(ev[driven, OFF_ROAD].sum())
    stats["reached_goal"] += int(goal.sum())
    return ended


def events_by_vehicle(ids: list, ev: np.ndarray) -> dict[str, list[str]]:
    """Vehicle id -> its events this step, for the slots with an outcome among them."""
    happened = np.flatnonzero(ev[:, _OUTCOME_EVENTS].any(axis=1))
    return {ids[s]: event_names(ev[s]) for s in happened.tolist() if ids[s] is not None}


def summary(stats: dict, vehicles: dict[str, str], last_events: dict) -> dict:
    """The episode's counts, the vehicles held now (id -> "observed" | "driven") and the last
    step's events by vehicle."""
    return {
        **stats,
        "observed": sum(x == "observed" for x in vehicles.values()),
        "driven": sum(x == "driven" for x in vehicles.values()),
        "vehicles": vehicles,
        "events": dict(last_events),
    }
