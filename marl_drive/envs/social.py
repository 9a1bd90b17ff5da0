"""Settings for social vehicles: bubbles that hand background traffic to zoo agents, and
vehicles a zoo agent drives from the start. Plain dataclasses, built from dicts too, so
they work from YAML (`env.overrides={bubbles: [...], social_agents: [...]}`).

    Bubble(zone={"circle": [x, y, r]}, agent="keep_lane-v0", airlock=10.0, capacity=10,
           vtypes=("car",))
    Bubble(zone={"polygon": [[x0, y0], [x1, y1], ...]}, agent=...)
    Bubble(zone={"circle": [dx, dy, r], "follow": "ego_0"}, agent=...)   # moves with ego_0
    SocialAgents(agent="keep_lane-v0", count=5)

A background vehicle entering a bubble's airlock (the margin of `airlock` metres around
its zone) is observed by the bubble's zoo agent; entering the zone itself, the zoo agent
drives it; leaving the zone, SUMO drives it again, on its own route. See docs/bubbles.md.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from ..constants import MAX_SOCIAL

ZONE_SHAPES = ("circle", "polygon")


def _number(value, where: str, positive: bool = False, allow_zero: bool = True) -> float:
    if not isinstance(value, numbers.Real) or isinstance(value, bool) or value != value:
        raise ValueError(f"{where}={value!r}: must be a number")
    number = float(value)
    if positive and not (number > 0 or (allow_zero and number == 0)):
        raise ValueError(f"{where}={value!r}: must be {'>= 0' if allow_zero else '> 0'}")
    return number


def _count(value, where: str, low: int = 1) -> int:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < low:
        raise ValueError(f"{where}={value!r}: must be an integer >= {low}")
    return int(value)


@dataclass(frozen=True)
class Zone:
    """Where a bubble is: a circle (centre, radius) or a polygon (vertices), in map metres;
    with `follow`, a circle whose centre is (dx, dy) in that ego's frame (x forward, y left)."""

    shape: str  # "circle" or "polygon"
    centre: tuple[float, float] = (0.0, 0.0)  # circle: map x, y; following: dx, dy in the ego frame
    radius: float = 0.0
    vertices: tuple[tuple[float, float], ...] = ()
    follow: str | None = None  # an ego id ("ego_0") the circle moves with

    @classmethod
    def parse(cls, value, where: str = "zone") -> Zone:
        if isinstance(value, Zone):
            return value
        if not isinstance(value, Mapping):
            raise ValueError(
                f"{where}={value!r}: give a dict such as {{'circle': [x, y, r]}}, "
                f"{{'polygon': [[x, y], ...]}} or {{'circle': [dx, dy, r], 'follow': 'ego_0'}}"
            )
        unknown = sorted(set(value) - {*ZONE_SHAPES, "follow"})
        shapes = [s for s in ZONE_SHAPES if s in value]
        if unknown or len(shapes) != 1:
            raise ValueError(
                f"{where}={dict(value)!r}: needs exactly one of {list(ZONE_SHAPES)} (and optionally "
                f"'follow'); unknown keys {unknown}"
            )
        follow = value.get("follow")
        if follow is not None and not (isinstance(follow, str) and follow.startswith("ego_")):
            raise ValueError(f"{where}.follow={follow!r}: must be an ego id such as 'ego_0'")
        if shapes[0] == "circle":
            c = value["circle"]
            if isinstance(c, (str, bytes)) or not hasattr(c, "__len__") or len(c) != 3:
                raise ValueError(f"{where}.circle={c!r}: must be [x, y, radius] (metres)")
            x, y = (_number(v, f"{where}.circle[{i}]") for i, v in enumerate(c[:2]))
            r = _number(c[2], f"{where}.circle radius", positive=True, allow_zero=False)
            return cls("circle", (x, y), r, (), follow)
        if follow is not None:
            raise ValueError(f"{where}: only a circle can follow an ego; got a polygon with follow={follow!r}")
        poly = value["polygon"]
        if isinstance(poly, (str, bytes)) or not hasattr(poly, "__len__") or len(poly) < 3:
            raise ValueError(f"{where}.polygon={poly!r}: must be a list of at least 3 [x, y] vertices")
        vertices: list[tuple[float, float]] = []
        for i, p in enumerate(poly):
            if isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 2:
                raise ValueError(f"{where}.polygon[{i}]={p!r}: must be [x, y]")
            vertices.append((_number(p[0], f"{where}.polygon[{i}]"), _number(p[1], f"{where}.polygon[{i}]")))
        area = 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(vertices, vertices[1:] + vertices[:1], strict=True))
        if abs(area) < 1e-6:
            raise ValueError(f"{where}.polygon={poly!r}: has no area (collinear or repeated vertices)")
        return cls("polygon", (0.0, 0.0), 0.0, tuple(vertices), None)


@dataclass(frozen=True)
class Bubble:
    """A zone where `agent` (a zoo name) takes over background vehicles.

    airlock: metres around the zone where vehicles are observed before being taken over.
    capacity: at most this many vehicles held at once (observed or driven).
    vtypes: SUMO vType ids it captures (None: every background type).
    """

    zone: Any
    agent: str = "keep_lane-v0"
    airlock: float = 10.0
    capacity: int = 10
    vtypes: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "zone", Zone.parse(self.zone))
        # > 0: vehicles are taken as they cross the airlock, so it must be wider than a step's travel
        object.__setattr__(self, "airlock", _number(self.airlock, "airlock", positive=True, allow_zero=False))
        object.__setattr__(self, "capacity", _count(self.capacity, "capacity"))
        if self.vtypes is not None:
            vtypes = (self.vtypes,) if isinstance(self.vtypes, str) else self.vtypes
            if not hasattr(vtypes, "__iter__") or not all(isinstance(v, str) and v for v in vtypes):
                raise ValueError(f"vtypes={self.vtypes!r}: must be a list of SUMO vType ids (or None for all)")
            object.__setattr__(self, "vtypes", tuple(vtypes))
        if not isinstance(self.agent, str):
            raise ValueError(f"agent={self.agent!r}: must be a zoo agent name such as 'keep_lane-v0'")


@dataclass(frozen=True)
class SocialAgents:
    """`count` vehicles driven by the zoo agent `agent` from the start of each episode, on
    missions from the scenario (its templates after the egos', or its `social_missions`)."""

    agent: str
    count: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.agent, str):
            raise ValueError(f"agent={self.agent!r}: must be a zoo agent name such as 'keep_lane-v0'")
        object.__setattr__(self, "count", _count(self.count, "count"))


def _parse(cls, value, where: str):
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(
            f"{where}={value!r}: give a {cls.__name__} or a dict with keys {[f.name for f in fields(cls)]}"
        )
    unknown = sorted(set(value) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid: {[f.name for f in fields(cls)]}")
    try:
        return cls(**value)
    except TypeError as exc:  # a required key is missing
        raise ValueError(f"{where}: {exc}") from None


def parse_list(cls, value, name: str) -> tuple:
    """A tuple of `cls` from a list of `cls` / dicts (errors name the entry)."""
    if value is None:
        return ()
    if isinstance(value, (Mapping, str, cls)) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name}={value!r}: must be a list (of {cls.__name__} or dicts)")
    out = []
    for i, item in enumerate(value):
        try:
            out.append(_parse(cls, item, f"{name}[{i}]"))
        except ValueError as exc:
            msg = str(exc)
            raise ValueError(msg if msg.startswith(f"{name}[") else f"{name}[{i}]: {msg}") from None
    return tuple(out)


def social_items(config):
    """(where, index, item) of every bubble, then every social agent group: the order of their slots."""
    for where, items in (("bubbles", config.bubbles), ("social_agents", config.social_agents)):
        for i, item in enumerate(items):
            yield where, i, item


def check_social(config, n_agents: int) -> None:
    """Followed egos exist and the social slots fit (the zoo names are checked by `make_core`)."""
    total = 0
    for where, i, item in social_items(config):
        total += item.capacity if isinstance(item, Bubble) else item.count
        follow = getattr(getattr(item, "zone", None), "follow", None)
        if follow is not None and follow not in {f"ego_{k}" for k in range(n_agents)}:
            raise ValueError(
                f"{where}[{i}].zone.follow={follow!r}: no such ego; egos are {[f'ego_{k}' for k in range(n_agents)]}"
            )
    if total > MAX_SOCIAL:
        raise ValueError(f"bubble capacities and social_agents counts add up to {total}; at most {MAX_SOCIAL}")
