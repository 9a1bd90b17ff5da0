"""Reading recordings back: `load(path)` checks and returns every field; `summary(path)`
reads only the metadata (the viewer's episode list)."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import schema


class ReplayError(ValueError):
    """A file that is not a readable marl_drive recording."""


@dataclass
class Recording:
    """One recorded episode: `meta` (dict) and `arrays` (every field of schema.FIELDS but meta)."""

    path: Path
    meta: dict
    arrays: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    @property
    def frames(self) -> int:
        return int(self.arrays["time"].shape[0])

    def vehicles(self, t: int) -> dict[str, np.ndarray]:
        """The vehicle columns of frame `t` (veh_* without the prefix, plus `ids`)."""
        if not 0 <= t < self.frames:
            raise IndexError(f"frame {t} is outside 0..{self.frames - 1} of {self.path}")
        a, b = self.arrays["veh_offsets"][t : t + 2]
        out = {name[4:]: self.arrays[name][a:b] for name in schema.VEHICLE_FIELDS}
        out["ids"] = self.arrays["vehicle_ids"][out["id"]]
        return out

    def ego_xy(self, slot: int) -> np.ndarray:
        """(frames, 2) position of ego `slot`, NaN where it is not in the simulation."""
        kind, s = self.arrays["veh_kind"], self.arrays["veh_slot"]
        mine = np.flatnonzero((kind == schema.EGO) & (s == slot))
        frame = np.searchsorted(self.arrays["veh_offsets"], mine, side="right") - 1
        xy = np.full((self.frames, 2), np.nan, np.float32)
        xy[frame, 0], xy[frame, 1] = self.arrays["veh_x"][mine], self.arrays["veh_y"][mine]
        return xy


def _open(path: Path):
    if not path.is_file():
        raise ReplayError(f"{path}: no such recording file")
    if path.stat().st_size == 0:
        raise ReplayError(f"{path}: the file is empty (still being written, or its writer stopped); record it again")
    try:
        return np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ReplayError(
            f"{path}: not a readable marl_drive recording (truncated or corrupt: {exc}); record the episode again"
        ) from None


def _meta(path: Path, data) -> dict:
    try:
        meta = json.loads(str(data["meta"]))
    except KeyError:
        raise ReplayError(f"{path}: an .npz file without a 'meta' entry is not a marl_drive recording") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ReplayError(
            f"{path}: its metadata is unreadable (truncated or corrupt: {exc}); record the episode again"
        ) from None
    if meta.get("format") != schema.FORMAT:
        raise ReplayError(f"{path}: format {meta.get('format')!r} is not {schema.FORMAT!r}")
    if meta.get("version") != schema.VERSION:
        raise ReplayError(
            f"{path}: recording format version {meta.get('version')!r}; this marl_drive reads version {schema.VERSION}"
        )
    return meta


def summary(path) -> dict:
    """The metadata of a recording (outcomes, frames, scenario, ...), without its arrays."""
    path = Path(path)
    with _open(path) as data:
        return _meta(path, data)


def load(path) -> Recording:
    """Read a recording written by `marl_drive.replay.record` (or `record=DIR` on the envs);
    a truncated or corrupt file, or one of another format, raises `ReplayError`."""
    path = Path(path)
    with _open(path) as data:
        meta = _meta(path, data)
        missing = [f for f in schema.FIELDS if f not in data.files]
        if missing:
            raise ReplayError(f"{path}: fields {missing} are missing; not a complete recording")
        try:
            arrays = {f: data[f] for f in schema.FIELDS if f != "meta"}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise ReplayError(
                f"{path}: its data are unreadable (truncated or corrupt: {exc}); record the episode again"
            ) from None
    _check(path, meta, arrays)
    return Recording(path, meta, arrays)


def _check(path: Path, meta: dict, a: dict) -> None:
    T, N = a["time"].shape[0], int(meta["n_agents"])
    off = a["veh_offsets"]
    problems = []
    if meta["frames"] != T:
        problems.append(f"{T} frames, the metadata says {meta['frames']}")
    if off.shape != (T + 1,) or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != a["veh_x"].shape[0]:
        problems.append("veh_offsets do not index the vehicle rows")
    rows = a["veh_x"].shape[0]
    problems += [f"{f} has {a[f].shape[0]} rows, not {rows}" for f in schema.VEHICLE_FIELDS if a[f].shape[0] != rows]
    problems += [
        f"{f} has shape {a[f].shape}, not ({T}, {N}, ...)" for f in schema.EGO_FIELDS if a[f].shape[:2] != (T, N)
    ]
    if rows and (a["veh_id"].min() < 0 or a["veh_id"].max() >= len(a["vehicle_ids"])):
        problems.append("veh_id points outside vehicle_ids")
    if a["tl_state"].shape != (T, a["tl_state"].shape[1]) or (
        a["map_tl_link"].size and a["map_tl_link"].max() >= a["tl_state"].shape[1]
    ):
        problems.append("traffic-light links point outside tl_state")
    if problems:
        raise ReplayError(f"{path}: inconsistent recording: {'; '.join(problems)}")
