"""The slot states of the social fleet's bubble slots, and the transitions between them:

    FREE -> OBSERVED   a background vehicle enters a bubble's airlock: captured, SUMO drives
    OBSERVED -> DRIVEN it enters the zone: taken over, a zoo agent drives (the env's modes)
    DRIVEN -> FREE     it leaves the zone: handed back to SUMO (its saved modes and, after
                       moveToXY, the rest of its saved route); not taken again until it has
                       left the airlock (cooldown)
    OBSERVED -> FREE   it leaves the airlock without entering

`BubbleTransitions` is a part of `SocialFleet` (a base class): it works on the fleet's slot
arrays (ids, state, owner, block, path_of, saved_*, cooldown) and its `bubbles`, `routes`,
`controller` and `stats`, all set up in `SocialFleet.__init__`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .sim import TraCIException, VehicleTable

if TYPE_CHECKING:
    from .bubbles import Bubbles
    from .core import DrivingCore
    from .observations import EgoState
    from .sim import Sim
    from .social_routes import FleetRoutes

FREE, OBSERVED, DRIVEN = 0, 1, 2  # slot states: empty, in an airlock (SUMO drives), driven by a zoo agent


class BubbleTransitions:
    """Capture, take over, hand back and free the fleet's slots (see the module docstring)."""

    if TYPE_CHECKING:  # what SocialFleet.__init__ sets up
        core: DrivingCore
        sim: Sim
        bubbles: Bubbles
        routes: FleetRoutes
        controller: Any  # LaneController or DynamicsController of the slots
        dynamic: bool
        own_modes: tuple[int, int]
        block: list[tuple[int, int]]  # (first, end) slot of each bubble, then of each agent group
        ids: list  # (n,) the vehicle id in each slot, None where free
        state: np.ndarray  # (n,) FREE / OBSERVED / DRIVEN
        owner: np.ndarray  # (n,) bubble of each slot; -1: placed vehicles
        sumo_driven: np.ndarray  # (n,) bool: the slot's agent leaves driving to SUMO
        ego: EgoState
        path_of: np.ndarray
        has_goal: np.ndarray
        goal_progress: np.ndarray
        saved_route: list[Any]
        saved_modes: np.ndarray  # (n, 2) speed and lane-change modes to restore
        _sync: np.ndarray
        cooldown: dict[str, int]
        stats: dict[str, int]

        @property
        def library(self) -> Any: ...

        def _fresh_slot(self, s: int, table: VehicleTable) -> None: ...

    def _free(self, s: int) -> None:
        self.state[s] = FREE
        self.ids[s] = None
        self.saved_route[s] = None

    def _bubbles(self, table: VehicleTable, rows: np.ndarray, ev: np.ndarray) -> None:
        """Bubble entries and exits of this update (`ev`: its (n, len(EVENTS)) event rows,
        cleared for slots refilled here: a vehicle that left this update had them set)."""
        core = self.core
        inner, outer = self.bubbles.test(table, core.ego, core.alive)
        # vehicles held: drive the ones that entered, hand back the ones that left
        held = np.flatnonzero((self.state != FREE) & (self.owner >= 0) & (rows >= 0))
        if held.size:
            own, r = self.owner[held], rows[held]
            ins, outs = inner[own, r], outer[own, r]
            st = self.state[held]
            for s in held[(st == OBSERVED) & ins].tolist():
                self._take_over(s)
            for s in held[(st == DRIVEN) & ~ins].tolist():
                if self._hand_back(s):
                    self.cooldown[self.ids[s]] = int(self.owner[s])
                    self._free(s)
            for s in held[(st == OBSERVED) & ~outs].tolist():
                self._free(s)
        # vehicles that may be taken: in an airlock, not an ego, not held, not cooling down
        free_row = np.ones(len(table.ids), bool)
        free_row[core.ego.row[core.alive & (core.ego.row >= 0)]] = False
        free_row[rows[(self.state != FREE) & (rows >= 0)]] = False
        for vid, bubble in list(self.cooldown.items()):
            row = table.row.get(vid)
            if row is None or not outer[bubble, row]:
                del self.cooldown[vid]
            else:
                free_row[row] = False
        entering = outer & ~inner & free_row & self.bubbles.takes(table, self.sim.vtype_code)
        for b in np.flatnonzero(entering.any(axis=1)).tolist():
            lo, hi = self.block[b]
            room = np.flatnonzero(self.state[lo:hi] == FREE) + lo
            cand = np.flatnonzero(entering[b] & free_row)[: room.size]
            if cand.size:
                slots = room[: cand.size]
                self._capture(slots, cand, table)
                ev[slots] = False  # the events of the vehicle that left the slot stay with it
                rows[slots] = cand
                free_row[cand] = False

    def _capture(self, slots: np.ndarray, table_rows: np.ndarray, table: VehicleTable) -> None:
        """Start observing the vehicles at `table_rows` in `slots` (SUMO still drives them)."""
        ids = [table.ids[r] for r in table_rows.tolist()]
        routes = [self.routes.of(v) for v in ids]
        path_rows = self.library.rows(routes)
        for s, vid, route, prow in zip(slots.tolist(), ids, routes, path_rows, strict=True):
            self.ids[s] = vid
            self.state[s] = OBSERVED
            self.path_of[s] = prow
            self.has_goal[s] = False  # a background vehicle's destination is its route's end
            self.goal_progress[s] = self.library.length[prow]
            self.saved_route[s] = route
            self.saved_modes[s] = self.sim.modes(vid)
            self._fresh_slot(s, table)
        self.stats["captured"] += len(ids)

    def _take_over(self, s: int) -> None:
        self.state[s] = DRIVEN
        if self.sumo_driven[s]:
            return  # an agent that leaves its vehicles to SUMO
        self.sim.set_modes(self.ids[s], *self.own_modes)
        if self.dynamic:
            self._sync[s] = True
        else:
            self.controller.commanded[s] = np.nan

    def _hand_back(self, s: int, force: bool = False) -> bool:
        """SUMO drives the vehicle again, on its route; False: not possible yet (retry)."""
        vid = self.ids[s]
        if not self.sumo_driven[s]:
            restored = not self.dynamic or self.routes.restore(
                vid, self.saved_route[s], self.path_of[s], self.ego.progress[s]
            )
            if not (restored or force):
                return False  # on a junction or off its route: keep driving it a little longer
            try:
                self.sim.set_modes(vid, *(int(x) for x in self.saved_modes[s]))
            except TraCIException:
                pass
        self.stats["released"] += 1
        return True
