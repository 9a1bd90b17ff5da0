"""Bubble geometry: which vehicles are inside each bubble's zone or its airlock, and which
vehicles a bubble may take (by vType). Zones are circles (centre, radius), polygons (radius
0, vertices; the airlock measured as distance to the edges) and circles that move with an
ego (centre in the ego's frame); `kernels.zones` tests every vehicle against every zone."""

from __future__ import annotations

import numpy as np

from ...scenarios.spec import EGO_TYPE
from . import kernels
from .observations import EgoState
from .sim import VehicleTable


class Bubbles:
    """The zones of the config's `bubbles` (`envs.social.Bubble`), in their order."""

    def __init__(self, bubbles, agent_ids: list[str]):
        self.count = len(bubbles)
        self.centre = np.array([complex(*b.zone.centre) for b in bubbles], complex)
        self.radius = np.array([b.zone.radius for b in bubbles], float)
        self.margin = np.array([b.airlock for b in bubbles], float)
        verts = [complex(*v) for b in bubbles for v in b.zone.vertices]
        self.vertices = np.array(verts or [0j], complex)
        self.first_vertex = np.concatenate(([0], np.cumsum([len(b.zone.vertices) for b in bubbles]))).astype(np.int64)
        self.follow = np.array([agent_ids.index(b.zone.follow) if b.zone.follow else -1 for b in bubbles], np.int64)
        self.vtypes = [None if b.vtypes is None else set(b.vtypes) for b in bubbles]
        self._allowed = np.zeros((self.count, 0), bool)  # (n_bubbles, n_vtype_codes), grown as types appear

    def __len__(self) -> int:
        return self.count

    def test(self, table: VehicleTable, ego: EgoState, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n_bubbles, n_vehicles) bool each: vehicles (table rows) inside each zone, and inside
        the zone or its airlock. A zone following an ego is off while that ego is not in SUMO."""
        centre, radius = self.centre.copy(), self.radius.copy()
        follows = np.flatnonzero(self.follow >= 0)
        if follows.size:
            e = self.follow[follows]
            here = alive[e] & (ego.row[e] >= 0)
            centre[follows] = ego.z[e] + self.centre[follows] * ego.u[e]
            radius[follows] = np.where(here, self.radius[follows], -1.0)
        m = len(table.ids)
        inner = np.zeros((self.count, m), bool)
        outer = np.zeros((self.count, m), bool)
        kernels.zones(table.z, centre, radius, self.margin, self.vertices, self.first_vertex, inner, outer)
        return inner, outer

    def takes(self, table: VehicleTable, vtype_code: dict[str, int]) -> np.ndarray:
        """(n_bubbles, n_vehicles) bool: which bubbles may take each vehicle by its vType (a
        bubble's `vtypes`, or every type but the egos'); `vtype_code`: the Sim's vType codes."""
        if self._allowed.shape[1] < len(vtype_code):
            allowed = np.zeros((self.count, len(vtype_code)), bool)
            for name, code in vtype_code.items():
                for b, types in enumerate(self.vtypes):
                    allowed[b, code] = name != EGO_TYPE and (types is None or name in types)
            self._allowed = allowed
        return self._allowed[:, table.vtype]
