"""Recorded episodes: `record(core, folder)` (or `record=DIR` on `make_env` /
`make_torchrl_env`) writes one file per episode, `load(path)` reads one back, and
`marl-drive view` replays them in the browser; `view(core)` (or `view=True` on the envs)
streams a running env to the same page. The format: docs/recording.md; the viewer: docs/viewer.md."""

from .live import LiveView, view
from .reader import Recording, ReplayError, load, summary
from .recorder import Recorder, record

__all__ = ["LiveView", "Recorder", "Recording", "ReplayError", "load", "record", "summary", "view"]
