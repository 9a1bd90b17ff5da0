"""Videos of recorded episodes (GIF or MP4) with a camera that frames what matters.

`render(rec)` draws every `every`-th frame of a `Recording` top-down with Pillow: the road
from the recorded lane shapes, vehicles as boxes coloured by kind, egos labelled by slot,
traffic lights. The camera fits the egos still in the simulation (their bounding box plus
`margin` metres) but never zooms out below `min_px_per_m` pixels per metre, so vehicles stay
readable on a long road (a merge is 1.2 km wide: fitting it into 400 pixels made cars dots);
it moves smoothly from frame to frame. `write(frames, path, fps)` writes a .gif or .mp4.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from . import schema

KIND_RGB = ((70, 130, 255), (230, 40, 40), (170, 80, 220), (230, 200, 40))  # as in the viewer page
GROUND, ROAD, MARKING = (30, 30, 30), (95, 95, 95), (200, 200, 200)
SIGNAL_RGB = {
    "r": (224, 0, 0),
    "R": (224, 0, 0),
    "y": (240, 208, 0),
    "Y": (240, 208, 0),
    "g": (0, 160, 0),
    "G": (0, 224, 0),
    "s": (255, 128, 0),
    "u": (255, 128, 0),
    "o": (128, 128, 128),
    "O": (128, 128, 128),
}


def _cameras(
    rec, frames: list[int], size: tuple[int, int], min_px_per_m: float, margin: float, smoothing: float
) -> list[tuple[float, float, float]]:
    """(centre x, centre y, pixels per metre) of each frame: the egos' box, smoothed."""
    W, H = size
    x0, y0, x1, y1 = (float(v) for v in rec["map_bounds"])
    fit_map = min(W / max(x1 - x0, 1.0), H / max(y1 - y0, 1.0))
    off, kind = rec["veh_offsets"], rec["veh_kind"]
    out, cam = [], None
    for t in frames:
        a, b = off[t], off[t + 1]
        egos = np.flatnonzero(kind[a:b] == schema.EGO) + a
        if egos.size:
            xs, ys = rec["veh_x"][egos], rec["veh_y"][egos]
            bx0, bx1, by0, by1 = xs.min() - margin, xs.max() + margin, ys.min() - margin, ys.max() + margin
            scale = max(min(W / (bx1 - bx0), H / (by1 - by0)), min_px_per_m)
            target = ((bx0 + bx1) / 2, (by0 + by1) / 2, min(scale, 4 * min_px_per_m))
        else:  # no ego left: stay where the camera was (or show the map)
            target = cam or ((x0 + x1) / 2, (y0 + y1) / 2, max(fit_map, 0.5))
        cam = target if cam is None else tuple(c + (1 - smoothing) * (g - c) for c, g in zip(cam, target, strict=False))
        out.append(cam)
    return out


def render(
    rec,
    size: tuple[int, int] = (640, 360),
    every: int = 1,
    min_px_per_m: float = 4.0,
    margin: float = 20.0,
    smoothing: float = 0.8,
) -> list[np.ndarray]:
    """(H, W, 3) uint8 images of frames 0, every, 2 * every, ... of `rec` (see the module docstring)."""
    W, H = size
    frames = list(range(0, rec.frames, max(1, int(every))))
    lane_off, lane_xy, lane_w = rec["map_lane_offsets"], rec["map_lane_xy"], rec["map_lane_width"]
    internal = rec["map_lane_internal"]
    j_off, j_xy = rec["map_junction_offsets"], rec["map_junction_xy"]
    lanes = [lane_xy[lane_off[i] : lane_off[i + 1]] for i in range(len(lane_w))]
    lane_box = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in lanes]).reshape(-1, 4)
    corners = np.array([0.5 + 0.5j, -0.5 + 0.5j, -0.5 - 0.5j, 0.5 - 0.5j])
    images = []
    for t, (cx, cy, s) in zip(frames, _cameras(rec, frames, size, min_px_per_m, margin, smoothing), strict=False):
        img = Image.new("RGB", (W, H), GROUND)
        draw = ImageDraw.Draw(img)

        def px(xy, cx=cx, cy=cy, s=s):  # this frame's camera
            return [(W / 2 + (x - cx) * s, H / 2 - (y - cy) * s) for x, y in xy]

        half_w, half_h = W / (2 * s), H / (2 * s)
        seen = (
            (lane_box[:, 2] >= cx - half_w - 10)
            & (lane_box[:, 0] <= cx + half_w + 10)
            & (lane_box[:, 3] >= cy - half_h - 10)
            & (lane_box[:, 1] <= cy + half_h + 10)
        )
        for j in range(len(j_off) - 1):
            shape = j_xy[j_off[j] : j_off[j + 1]]
            if len(shape) >= 3:
                draw.polygon(px(shape), fill=ROAD)
        for i in np.flatnonzero(seen).tolist():
            draw.line(px(lanes[i]), fill=ROAD, width=max(1, int(round(lane_w[i] * s))), joint="curve")
        for i in np.flatnonzero(seen & ~internal).tolist():
            p = lanes[i]
            d = np.diff(p, axis=0)
            n = np.column_stack((-d[:, 1], d[:, 0])) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
            n = np.vstack((n[:1], (n[:-1] + n[1:]) / 2, n[-1:])) if len(n) > 1 else np.vstack((n, n))
            for side in (0.5, -0.5):
                draw.line(px(p + side * lane_w[i] * n), fill=MARKING, width=1)
        states = rec["tl_state"][t]
        for (x, y), link in zip(rec["map_tl_xy"], rec["map_tl_link"], strict=False):
            ((u, v),) = px([(x, y)])
            r = max(2.0, 0.7 * s)
            draw.ellipse((u - r, v - r, u + r, v + r), fill=SIGNAL_RGB.get(chr(states[link]), (128, 128, 128)))
        a, b = rec["veh_offsets"][t], rec["veh_offsets"][t + 1]
        z = rec["veh_x"][a:b] + 1j * rec["veh_y"][a:b]
        u = np.exp(1j * rec["veh_heading"][a:b])
        low = 3.0 / s  # at least 3 pixels long and wide
        length = np.maximum(rec["veh_length"][a:b], low)
        width = np.maximum(rec["veh_width"][a:b], low)
        boxes = z[:, None] + u[:, None] * (length[:, None] * corners.real + 1j * width[:, None] * corners.imag)
        kind, slot = rec["veh_kind"][a:b], rec["veh_slot"][a:b]
        for r in range(b - a):
            draw.polygon(px(np.column_stack((boxes[r].real, boxes[r].imag))), fill=KIND_RGB[int(kind[r]) % 4])
        for r in np.flatnonzero(kind == schema.EGO).tolist():
            ((x, y),) = px([(z[r].real, z[r].imag)])
            label, top = str(int(slot[r])), y - max(length[r], width[r]) * s / 2 - 12  # above the box
            draw.text((x - 2, top + 1), label, fill=(0, 0, 0))
            draw.text((x - 3, top), label, fill=(255, 255, 255))
        draw.text((6, 4), f"{rec.meta['scenario']}  t = {float(rec['time'][t]):.1f} s", fill=(220, 220, 220))
        images.append(np.asarray(img, np.uint8))
    return images


def _palette() -> Image.Image:
    """The renderer's own colours (and greys for the text), so GIF frames are mapped onto
    them directly: ten times faster than an adaptive palette per frame."""
    colours = [GROUND, ROAD, MARKING, *KIND_RGB, *SIGNAL_RGB.values(), (255, 255, 255), (0, 0, 0), (220, 220, 220)]
    colours = list(dict.fromkeys(colours + [(g, g, g) for g in range(0, 256, 16)]))
    flat = [c for rgb in colours for c in rgb]
    image = Image.new("P", (1, 1))
    image.putpalette(flat + flat[-3:] * (256 - len(colours)))
    return image


def write(frames: list[np.ndarray], path, fps: float) -> Path:
    """Write `frames` as a .gif (Pillow) or .mp4 (imageio with ffmpeg)."""
    path = Path(path)
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    if path.suffix.lower() == ".gif":
        palette = _palette()
        images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=max(20, int(1000 / fps)), loop=0)
    elif path.suffix.lower() == ".mp4":
        try:
            import imageio.v3 as iio

            iio.imwrite(path, np.stack(frames), fps=fps)
        except (ImportError, ValueError, RuntimeError) as exc:
            raise ValueError(
                f"writing {path} needs imageio with ffmpeg (pip install 'imageio[ffmpeg]'); or write a .gif ({exc})"
            ) from None
    else:
        raise ValueError(f"{path}: give a .gif or .mp4 file name")
    return path
