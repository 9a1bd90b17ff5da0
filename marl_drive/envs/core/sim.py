"""The one place that talks to SUMO: libsumo in-process, read into numpy arrays.

libsumo holds one simulation per process (a second `start` silently replaces the first),
so a `Sim` claims the process while it is open and a second one raises a clear error.
Reads use plain libsumo getters mapped over the id list (cheaper than subscriptions in
libsumo) and are converted with `np.fromiter`.
"""

from __future__ import annotations

import functools
import inspect
import weakref
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import chain, repeat
from time import perf_counter

import libsumo
import numpy as np
from libsumo import _libsumo

from ...constants import JUNCTION_FOE_FIELDS, SIGNAL_COLOURS, SIGNAL_FIELDS
from ...scenarios.cache import sumo_binary
from .kernels import vehicle_frames

SUMO_BINARY = sumo_binary("sumo")

TraCIException = libsumo.TraCIException  # a problem with one vehicle or command
FatalTraCIError = libsumo.FatalTraCIError  # the simulation itself is gone

_owner: Callable[[], Sim | None] = lambda: None  # noqa: E731 - weak reference to the Sim holding this process's simulation


class SimulationError(RuntimeError):
    """SUMO failed in a way the current episode cannot recover from; `reset()` restarts it."""


def _fatal_while(doing: str):
    """Decorator of `Sim` methods: a FatalTraCIError (the simulation is gone) closes the Sim
    and becomes a SimulationError "SUMO failed while <doing>: ..."; `doing` is formatted with
    the call's arguments by name ("adding {vid}")."""

    def decorate(method):
        signature = inspect.signature(method)

        @functools.wraps(method)
        def guarded(self, *args, **kwargs):
            try:
                return method(self, *args, **kwargs)
            except FatalTraCIError as exc:
                self._fatal(exc, doing.format(**signature.bind(self, *args, **kwargs).arguments))

        return guarded

    return decorate


@dataclass
class VehicleTable:
    """Every vehicle in the simulation after a step, as arrays (row order = `ids`)."""

    ids: tuple[str, ...]
    row: dict[str, int]  # vehicle id -> row
    z: np.ndarray  # (n,) complex: centre of the vehicle box x + iy, metres
    u: np.ndarray  # (n,) complex: unit heading exp(i * heading)
    heading: np.ndarray  # (n,) yaw, radians, counter-clockwise from +x
    speed: np.ndarray  # (n,) m/s
    length: np.ndarray  # (n,) m
    width: np.ndarray  # (n,) m
    vtype: np.ndarray | None = None  # (n,) int: SUMO vType of each vehicle, a code of `Sim.vtype_code`

    @property
    def xy(self) -> np.ndarray:
        """(n, 2) centres."""
        return np.column_stack((self.z.real, self.z.imag))


@dataclass
class EgoReadings:
    """Per-ego values only egos need, for the egos present in SUMO (order = `ids`)."""

    ids: list[str]
    lane_row: np.ndarray  # (k,) row of the current lane in the road map, -1 if off the road
    lane_index: np.ndarray  # (k,)
    lane_pos: np.ndarray  # (k,) metres along the current lane
    lateral: np.ndarray  # (k,) lateral offset from the lane centre, metres (left +)
    route_index: np.ndarray  # (k,)
    accel: np.ndarray  # (k,) m/s^2
    signals: np.ndarray | None = None  # (k, len(SIGNAL_FIELDS)) the next traffic light, when asked for
    # (k, K, len(JUNCTION_FOE_FIELDS)) and (k, K) mask: the junction foes, when asked for
    foes: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class StepReport:
    """What SUMO reported during the steps since the last report (ids as sets)."""

    collided: set
    arrived: set
    teleported: set

    def update(self, other: StepReport) -> None:
        self.collided |= other.collided
        self.arrived |= other.arrived
        self.teleported |= other.teleported


class Sim:
    """A libsumo simulation of one scenario: start once, `load` to reset in place."""

    def __init__(self, base_args: Sequence[str]):
        self.base_args = list(base_args)
        self.sumo_seconds = 0.0  # wall time spent inside SUMO's steps (for benchmarks)
        self._running = False
        self._sizes: dict[str, tuple[float, float]] = {}
        self._vtypes: dict[str, int] = {}  # vehicle id -> vType code
        self.vtype_code: dict[str, int] = {}  # SUMO vType id -> code (kept across resets)
        self._last_ids = None
        self._route_ids: dict[tuple, str] = {}  # ego routes added to this simulation
        self._lengths: dict[str, float] = {}  # lane id -> length (the network is fixed per simulation)
        self._crossing: dict[str, tuple[str, ...]] = {}  # internal lane -> the internal lanes crossing it
        self._chains: dict[str, tuple[str, ...]] = {}  # internal lane -> it and the internal lanes after it
        # the compiled functions behind libsumo's Python wrappers: same results, less overhead
        self._get_pos, self._get_angle, self._get_speed = (
            _libsumo.vehicle_getPosition,
            _libsumo.vehicle_getAngle,
            _libsumo.vehicle_getSpeed,
        )

    # -- lifecycle -------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Start SUMO (first call, or after a failure) or reload it in place with `seed`."""
        global _owner
        owner = _owner()
        if owner is not None and owner is not self and owner.running:
            raise RuntimeError(
                "another marl_drive environment already runs a SUMO simulation in this process; "
                "libsumo allows only one per process. Close it first (env.close()), or run "
                "environments in separate processes (e.g. torchrl ParallelEnv)."
            )
        args = self.base_args + ["--seed", str(int(seed))]
        try:
            if self._running:
                libsumo.load(args)
            else:
                libsumo.start([SUMO_BINARY] + args)  # replaces the simulation of an env dropped unclosed
                self._running = True
                _owner = weakref.ref(self)
        except Exception as exc:  # noqa: BLE001 - libsumo raises several kinds
            self.close()
            raise SimulationError(f"SUMO failed to start with arguments {args}: {exc}") from exc
        self._sizes.clear()
        self._vtypes.clear()
        self._route_ids.clear()
        self._last_ids = None

    def close(self) -> None:
        global _owner
        if self._running:
            try:
                libsumo.close()
            except Exception:  # noqa: BLE001 - closing a broken simulation may fail too
                pass
            self._running = False
        if _owner() is self:
            _owner = lambda: None  # noqa: E731

    @property
    def running(self) -> bool:
        return self._running

    @_fatal_while("reading the time")
    def time(self) -> float:
        return _libsumo.simulation_getTime()

    # -- stepping --------------------------------------------------------------------
    def step(self, n: int = 1) -> StepReport:
        """Advance `n` SUMO steps, collecting collisions, arrivals and teleports."""
        v = _libsumo  # the compiled calls: libsumo.simulationStep adds step listeners, which we have none of
        collided: set = set()
        arrived: set = set()
        teleported: set = set()
        start = perf_counter()
        try:
            for _ in range(n):
                v.simulation_step(0.0)
                collided.update(v.simulation_getCollidingVehiclesIDList())
                arrived.update(v.simulation_getArrivedIDList())
                teleported.update(v.simulation_getStartingTeleportIDList())
        except Exception as exc:  # noqa: BLE001 - any failure inside a step is fatal
            self.close()
            raise SimulationError(f"SUMO failed during a simulation step: {exc}") from exc
        self.sumo_seconds += perf_counter() - start
        for vid in arrived:  # gone: an id added again later (a scene reset) is read afresh
            self._sizes.pop(vid, None)
            self._vtypes.pop(vid, None)
        return StepReport(collided, arrived, teleported)

    # -- reading ---------------------------------------------------------------------
    def _fatal(self, exc: Exception, doing: str):
        self.close()
        raise SimulationError(f"SUMO failed while {doing}: {exc}; call reset() to start a new simulation") from exc

    @_fatal_while("reading vehicles")
    def read_table(self) -> VehicleTable:
        ids = libsumo.vehicle.getIDList()
        n = len(ids)
        front = np.fromiter(chain.from_iterable(map(self._get_pos, ids)), float, 2 * n).view(np.complex128)
        angle = np.fromiter(map(self._get_angle, ids), float, n)
        speed = np.fromiter(map(self._get_speed, ids), float, n)
        if ids != self._last_ids:  # sizes and rows change only when vehicles come or go
            sizes, vtypes, codes = self._sizes, self._vtypes, self.vtype_code
            for vid in ids:
                if vid not in sizes:
                    sizes[vid] = (libsumo.vehicle.getLength(vid), libsumo.vehicle.getWidth(vid))
                    vtypes[vid] = codes.setdefault(libsumo.vehicle.getTypeID(vid), len(codes))
            self._lw = np.array([sizes[i] for i in ids], dtype=float).reshape(n, 2)
            self._vt = np.fromiter(map(vtypes.__getitem__, ids), np.int64, n)
            self._half_len = 0.5 * self._lw[:, 0]
            self._rows = dict(zip(ids, range(n), strict=True))
            self._last_ids = ids
        lw = self._lw
        # SUMO reports the front bumper and a compass angle; the box centre is half a length behind
        z, u, heading = np.empty(n, complex), np.empty(n, complex), np.empty(n)
        vehicle_frames(front, angle, self._half_len, z, u, heading)
        return VehicleTable(ids, self._rows, z, u, heading, speed, lw[:, 0], lw[:, 1], self._vt)

    @_fatal_while("reading the egos")
    def read_egos(
        self,
        ids: list[str],
        lane_row: dict,
        signal_range: float | None = None,
        foes: tuple[int, float] | None = None,
    ) -> EgoReadings:
        """Ego-only readings; `lane_row` maps lane ids to map rows (-1 for no lane); with a
        `signal_range`, also the next traffic light within it (the `signals` observation);
        with `foes` = (K, metres), the K nearest junction foes (`junction_foes`)."""
        v = _libsumo
        k = len(ids)
        lanes = list(map(v.vehicle_getLaneID, ids))
        lane_pos = np.fromiter(map(v.vehicle_getLanePosition, ids), float, k)
        return EgoReadings(
            ids=ids,
            lane_row=np.fromiter(map(lane_row.get, lanes, repeat(-1)), np.int64, k),
            lane_index=np.fromiter(map(v.vehicle_getLaneIndex, ids), np.int64, k),
            lane_pos=lane_pos,
            lateral=np.fromiter(map(v.vehicle_getLateralLanePosition, ids), float, k),
            route_index=np.fromiter(map(v.vehicle_getRouteIndex, ids), np.int64, k),
            accel=np.fromiter(map(v.vehicle_getAcceleration, ids), float, k),
            signals=None if signal_range is None else self.next_signals(ids, signal_range),
            foes=None if foes is None else self.junction_foes(ids, lanes, lane_pos, *foes),
        )

    def junction_foes(
        self, ids: Sequence[str], lanes: Sequence[str], lane_pos: np.ndarray, k: int, distance: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(len(ids), k, len(JUNCTION_FOE_FIELDS)) features and (len(ids), k) mask: for each
        vehicle (on `lanes` at `lane_pos` metres, as read_egos reads them), the vehicles
        whose path through a junction within `distance` metres ahead conflicts with its own,
        one row per foe at its nearest conflict, nearest first (ties: the nearer foe).

        Two sources. SUMO's getJunctionFoes gives the foes approaching a conflict point, with
        both distances and the right of way; conflicts that either vehicle has cleared, and
        foes not approaching (SUMO reports those about 10 km away), are left out. It may miss
        vehicles already inside the junction, so the vehicles on the internal lanes that
        cross the vehicle's path through it (the internal lane it is on or enters next and
        those that follow it) are added, unless SUMO reported them: their distances are to
        the start of the internal lanes (the foe's is zero or negative), and the vehicle
        yields to them. libsumo has no batched form: a few calls per vehicle."""
        n = len(ids)
        out = np.zeros((n, k, len(JUNCTION_FOE_FIELDS)), np.float32)
        mask = np.zeros((n, k), np.int8)
        v = _libsumo
        occupants: dict[str, tuple] = {}  # internal lane -> its vehicles this step
        for i, (vid, lane, pos) in enumerate(zip(ids, lanes, lane_pos.tolist(), strict=True)):
            nearest: dict[str, tuple] = {}
            reported = set()
            for foe, ego_d, foe_d, ego_exit, foe_exit, _el, _fl, ego_yields, foe_yields in v.vehicle_getJunctionFoes(
                vid, distance
            ):
                reported.add(foe)
                if ego_exit <= 0 or foe_exit <= 0 or foe_d < -distance:
                    continue
                if foe not in nearest or ego_d < nearest[foe][0]:
                    nearest[foe] = (ego_d, foe_d, ego_exit, foe_exit, ego_yields, foe_yields)
            for foe, row in self._foes_inside(vid, lane, pos, distance, occupants):
                if foe not in reported and (foe not in nearest or row[0] < nearest[foe][0]):
                    nearest[foe] = row
            rows = sorted(nearest.items(), key=lambda item: item[1][:2])[:k]  # nearest conflict, then nearest foe
            for j, (foe, (ego_d, foe_d, ego_exit, foe_exit, ego_yields, foe_yields)) in enumerate(rows):
                out[i, j] = (ego_d, foe_d, ego_exit, foe_exit, v.vehicle_getSpeed(foe), ego_yields, foe_yields)
                mask[i, j] = 1
        return out, mask

    def _foes_inside(
        self, vid: str, lane: str, pos: float, distance: float, occupants: dict
    ) -> list[tuple[str, tuple]]:
        """The vehicles on internal lanes that cross `vid`'s path through the junction it is
        in or enters next (within `distance`; `vid` is `pos` metres along `lane`), as
        junction-foe rows measured to the start of those lanes. Nothing for a vehicle on no
        lane (a bicycle-model ego off the road)."""
        v = _libsumo
        if not lane:
            return []
        if lane.startswith(":"):  # inside the junction: from the lane it is on
            chain, ego_d = self._internal_chain(lane), -pos
        else:  # approaching: from the internal lane its next link enters
            ego_d = self._lane_length(lane) - pos
            if ego_d > distance:
                return []
            links = v.vehicle_getNextLinks(vid)
            if not links or not links[0][4].startswith(":"):
                return []
            chain = self._internal_chain(links[0][4])
        ego_exit = ego_d + sum(map(self._lane_length, chain))
        found = []
        for foe_lane in {f for internal in chain for f in self._internal_foes(internal)}:
            if foe_lane not in occupants:
                occupants[foe_lane] = v.lane_getLastStepVehicleIDs(foe_lane)
            for foe in occupants[foe_lane]:
                if foe != vid:
                    foe_pos = v.vehicle_getLanePosition(foe)
                    found.append((foe, (ego_d, -foe_pos, ego_exit, self._lane_length(foe_lane) - foe_pos, True, False)))
        return found

    def _internal_chain(self, lane: str) -> tuple[str, ...]:
        """Internal `lane` and the internal lanes that follow it through the junction (a turn
        SUMO splits at an internal junction has two or more); fixed per network."""
        chain = self._chains.get(lane)
        if chain is None:
            parts = [lane]
            while len(parts) < 8:
                links = _libsumo.lane_getLinks(parts[-1])
                if not links or not links[0][4].startswith(":"):
                    break
                parts.append(links[0][4])
            chain = self._chains[lane] = tuple(parts)
        return chain

    def _lane_length(self, lane: str) -> float:
        length = self._lengths.get(lane)
        if length is None:
            length = self._lengths[lane] = _libsumo.lane_getLength(lane)
        return length

    def _internal_foes(self, lane: str) -> tuple[str, ...]:
        """The internal lanes that cross internal `lane` (SUMO's lane.getInternalFoes; fixed per network)."""
        foes = self._crossing.get(lane)
        if foes is None:
            foes = self._crossing[lane] = tuple(_libsumo.lane_getInternalFoes(lane))
        return foes

    def next_signals(self, ids: Sequence[str], signal_range: float) -> np.ndarray:
        """(k, len(SIGNAL_FIELDS)): the next traffic light ahead on each vehicle's route
        within `signal_range` metres (all zero when there is none). libsumo answers one
        vehicle at a time (getNextTLS has no batched form), so this is one call per vehicle."""
        out = np.zeros((len(ids), len(SIGNAL_FIELDS)), np.float32)
        get = _libsumo.vehicle_getNextTLS
        for i, vid in enumerate(ids):
            for _tls, _link, distance, state in get(vid):
                if distance <= signal_range:
                    out[i, 0] = 1.0
                    out[i, 1] = distance
                    column = SIGNAL_COLOURS.get(state)
                    if column is not None:
                        out[i, column] = 1.0
                break  # the nearest one only
        return out

    # -- ego commands ----------------------------------------------------------------
    @_fatal_while("adding {vid}")
    def add_vehicle(
        self,
        vid: str,
        route: Iterable[str],
        *,
        type_id: str,
        lane: int,
        pos: float,
        speed: float,
        speed_mode: int,
        lane_change_mode: int,
    ) -> None:
        route = list(route)
        route_id = self._route_ids.get(tuple(route))
        if route_id is None:  # each distinct route is added once per simulation
            route_id = self._route_ids[tuple(route)] = f"{vid}__route{len(self._route_ids)}"
            libsumo.route.add(route_id, route)
        libsumo.vehicle.add(
            vid,
            route_id,
            typeID=type_id,
            depart="now",
            departLane=str(lane),
            departPos=str(pos),
            departSpeed=str(speed),
        )
        libsumo.vehicle.setSpeedMode(vid, speed_mode)
        libsumo.vehicle.setLaneChangeMode(vid, lane_change_mode)

    @_fatal_while("reading the driving modes of {vid}")
    def modes(self, vid: str) -> tuple[int, int]:
        """(speed mode, lane-change mode) of a vehicle."""
        return libsumo.vehicle.getSpeedMode(vid), libsumo.vehicle.getLaneChangeMode(vid)

    @_fatal_while("reading the route of {vid}")
    def route(self, vid: str) -> tuple[tuple[str, ...], int]:
        """(the edges of a vehicle's route, the index of its current edge in it)."""
        return tuple(libsumo.vehicle.getRoute(vid)), libsumo.vehicle.getRouteIndex(vid)

    @_fatal_while("reading the route of {vid}")
    def route_id(self, vid: str) -> str:
        return _libsumo.vehicle_getRouteID(vid)

    @_fatal_while("reading the road of {vid}")
    def road(self, vid: str) -> str:
        """The id of the edge a vehicle is on (junction edges start with ':')."""
        return libsumo.vehicle.getRoadID(vid)

    @_fatal_while("setting the route of {vid}")
    def set_route(self, vid: str, edges: Sequence[str]) -> None:
        """Replace a vehicle's route; the first edge must be the one it is on."""
        libsumo.vehicle.setRoute(vid, list(edges))

    @_fatal_while("setting the driving modes of {vid}")
    def set_modes(self, vid: str, speed_mode: int, lane_change_mode: int) -> None:
        """Speed and lane-change modes; any speed command is dropped (SUMO's own speed)."""
        libsumo.vehicle.setSpeedMode(vid, speed_mode)
        libsumo.vehicle.setLaneChangeMode(vid, lane_change_mode)
        libsumo.vehicle.setSpeed(vid, -1)

    @_fatal_while("placing {vid}")
    def place(self, vid: str, x: float, y: float, angle: float, speed: float) -> None:
        """Put a vehicle's front bumper at (x, y) with SUMO angle `angle` (degrees) and speed."""
        _libsumo.vehicle_moveToXY(vid, "", -1, x, y, angle, 2)
        _libsumo.vehicle_setSpeed(vid, speed)

    @_fatal_while("sending speed and lane commands to the egos")
    def lane_commands(
        self,
        ids: Sequence[str],
        speed_slots: list[int],
        speeds: list[float],
        change_slots: list[int],
        directions: list[int],
        duration: float,
    ) -> list[int]:
        """setSpeed for `ids[speed_slots]`, then changeLaneRelative (+1 left, -1 right) over
        `duration` seconds for `ids[change_slots]`; returns the slots SUMO refused a command."""
        refused = []
        set_speed, change_lane = _libsumo.vehicle_setSpeed, _libsumo.vehicle_changeLaneRelative
        for i, speed in zip(speed_slots, speeds, strict=True):
            try:
                set_speed(ids[i], speed)
            except TraCIException:
                refused.append(i)
        for i, direction in zip(change_slots, directions, strict=True):
            try:
                change_lane(ids[i], direction, duration)
            except TraCIException:
                refused.append(i)
        return refused

    @_fatal_while("listing vehicles")
    def scene_vehicles(self, prefix: str) -> list[str]:
        """Ids of every vehicle whose id starts with `prefix`, in the network or waiting to be
        inserted ("" = all)."""
        ids = chain(libsumo.vehicle.getIDList(), libsumo.simulation.getPendingVehicles())
        return [v for v in ids if v.startswith(prefix)]

    def remove_vehicles(self, ids: Sequence[str]) -> None:
        """Remove vehicles (present or pending) and forget what was cached about their ids, so
        that a vehicle later added under the same id is read afresh."""
        ids = list(ids)
        for vid in ids:
            self.remove(vid)
        self.forget(ids)

    def forget(self, ids: Iterable[str]) -> None:
        """Drop the cached size and vType of these vehicle ids (read again when next seen)."""
        for vid in ids:
            self._sizes.pop(vid, None)
            self._vtypes.pop(vid, None)
        self._last_ids = None

    @_fatal_while("restarting traffic lights")
    def restart_lights(self, tls_ids: Sequence[str]) -> None:
        """Put traffic lights back at the start of their first phase."""
        for tls in tls_ids:
            libsumo.trafficlight.setPhase(tls, 0)

    @_fatal_while("reading traffic lights")
    def light_states(self, tls_ids: Sequence[str]) -> str:
        """The signal states of `tls_ids` as one string, each light's links in order
        ("GGrr..." as SUMO's red-yellow-green state: r, y, g, G, s, u, o, O)."""
        get = _libsumo.trafficlight_getRedYellowGreenState
        return "".join(map(get, tls_ids))

    @_fatal_while("adding {entry[id]}")
    def add_background(self, entry: dict) -> None:
        """Insert a background vehicle now: `entry` has id, route (a loaded route id), type,
        and optionally departLane, departPos, departSpeed as SUMO strings."""
        try:
            libsumo.vehicle.add(
                entry["id"],
                entry["route"],
                typeID=entry.get("type", "DEFAULT_VEHTYPE"),
                depart="now",
                departLane=str(entry.get("departLane", "first")),
                departPos=str(entry.get("departPos", "base")),
                departSpeed=str(entry.get("departSpeed", "0")),
            )
            for stop in entry.get("stops", ()):
                edge, _, lane = stop["lane"].rpartition("_")
                libsumo.vehicle.setStop(
                    entry["id"],
                    edge,
                    pos=float(stop.get("endPos", 1.0)),
                    laneIndex=int(lane),
                    duration=float(stop.get("duration", -1)),
                    until=float(stop.get("until", -1)),
                )
        except TraCIException:
            pass  # a vehicle SUMO refuses (e.g. an unknown route) is skipped, as SUMO would

    @_fatal_while("removing {vid}")
    def remove(self, vid: str) -> None:
        try:
            libsumo.vehicle.remove(vid)
        except TraCIException:
            pass  # already gone (arrived or removed by SUMO)
