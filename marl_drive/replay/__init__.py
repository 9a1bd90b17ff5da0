"""Recorded episodes: `record(core, folder)` (or `record=DIR` on `make_env` /
`make_torchrl_env`) writes one file per episode, `load(path)` reads one back, and
`marl-drive view` replays them in the browser (`serve`). The format: docs/recording.md."""
from .reader import Recording, ReplayError, load, summary
from .recorder import Recorder, record

__all__ = ["Recorder", "Recording", "ReplayError", "load", "record", "summary"]
