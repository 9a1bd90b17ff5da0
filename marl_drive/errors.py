"""Errors shared by the layers: a bad config is named before anything starts."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad training config: unknown key, wrong type, bad value or combination."""
