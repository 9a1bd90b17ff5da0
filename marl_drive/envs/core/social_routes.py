"""Routes of the social fleet's vehicles: the route paths they are tracked on (the placed
vehicles' routes first, then each distinct route of a captured vehicle, added when it is
met) and, when a vehicle we moved is handed back, what is left of the route it came with."""

from __future__ import annotations

import numpy as np

from .roadmap import RoadMap, RouteLibrary
from .sim import Sim, TraCIException


class FleetRoutes:
    """`library` (rows of route paths, indexed by the fleet's `path_of`) and the routes'
    readings from SUMO."""

    def __init__(self, sim: Sim, roadmap: RoadMap, spacing: float, placed_routes):
        self.sim = sim
        self.library = RouteLibrary(roadmap, spacing)
        self.placed_rows = self.library.rows(placed_routes)
        self.n_placed = len(self.library)  # rows of the placed routes come first
        self._by_id: dict[str, tuple[str, ...]] = {}  # SUMO route id -> edges (routes do not change)

    def forget_captured(self, limit: int) -> None:
        """Between episodes, when no captured vehicle uses a row: past `limit` rows of
        captured routes, drop them all (a network where every vehicle has a route of its own
        would grow the library for ever)."""
        if len(self.library) > self.n_placed + limit:
            self.library.forget_after(self.n_placed)
            self._by_id.clear()

    def of(self, vid: str) -> tuple[str, ...]:
        """A vehicle's route edges; vehicles of one named route share one reading."""
        route_id = self.sim.route_id(vid)
        route = self._by_id.get(route_id)
        if route is None:
            route = self.sim.route(vid)[0]
            if not route_id.startswith("!"):  # SUMO's ids for replaced routes are per vehicle
                self._by_id[route_id] = route
        return route

    def restore(self, vid: str, saved: tuple[str, ...], row: int, progress: float) -> bool:
        """moveToXY may remap a vehicle's route: put the rest of `saved`, the route it came with
        (library row `row`, `progress` metres along it), back; False: not possible here (on a
        junction, or off that route)."""
        route, index = self.sim.route(vid)
        rest = route[index:]
        if len(rest) <= len(saved) and rest == saved[len(saved) - len(rest) :]:
            return True  # still the tail of the route it came with
        road = self.sim.road(vid)
        # where our progress puts it on the saved route (the route may pass an edge more than once)
        edge = int(np.searchsorted(self.library.offsets[row], progress, "right")) - 1
        at = [i for i in range(max(edge - 1, 0), len(saved)) if saved[i] == road]
        if not at:
            return False
        try:
            self.sim.set_route(vid, saved[at[0] :])
        except TraCIException:
            return False
        return True
