"""Tiny helpers to write SUMO XML deterministically (same inputs -> same bytes)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any
from xml.sax.saxutils import quoteattr


def fmt(value: Any) -> str:
    """An attribute value as SUMO reads it: floats rounded to 2 mm, bools lowercase."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.3f}".rstrip("0").rstrip(".") if value == value else "nan"
    return str(value)


def element(tag: str, attrs: Mapping[str, Any], children: Iterable[str] = (), indent: int = 1) -> str:
    """One XML element on its own line(s); `children` are already-formatted lines."""
    pad = "    " * indent
    text = " ".join(f"{k}={quoteattr(fmt(v))}" for k, v in attrs.items() if v is not None)
    children = list(children)
    if not children:
        return f"{pad}<{tag} {text}/>"
    return "\n".join([f"{pad}<{tag} {text}>", *children, f"{pad}</{tag}>"])


def document(root: str, lines: Iterable[str]) -> str:
    """A whole XML file with root element `root` holding `lines`."""
    head = ['<?xml version="1.0" encoding="UTF-8"?>', f"<{root}>"]
    return "\n".join([*head, *lines, f"</{root}>", ""])


def shape(points: Iterable[tuple[float, float]]) -> str:
    """A SUMO shape attribute: 'x,y x,y ...' in metres."""
    return " ".join(f"{fmt(float(x))},{fmt(float(y))}" for x, y in points)
