"""The static map as a raster, drawn once per scenario: road surface and lane markings.

Ego-centred grids and images sample this raster instead of drawing lanes every step.
Drawn with Pillow: lanes as thick polylines, junctions as polygons, lane edges as lines.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

OFF_ROAD, ROAD, MARKING = 0, 1, 2

# colours of the top-down images: map codes, then route and vehicles
PALETTE = np.array(
    [
        (30, 30, 30),  # off road
        (95, 95, 95),  # road surface
        (235, 235, 235),  # lane marking
        (60, 180, 75),  # the ego's route
        (230, 40, 40),  # the ego itself
        (255, 165, 0),  # other egos
        (70, 130, 255),  # background vehicles
    ],
    np.uint8,
)
ROUTE, THIS_EGO, OTHER_EGO, BACKGROUND = 3, 4, 5, 6


def _offset(shape: np.ndarray, d: float) -> np.ndarray:
    """The polyline `shape` (k, 2) shifted sideways by d metres (left positive)."""
    seg = np.diff(shape, axis=0)
    seg /= np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)[:, None]
    tangent = np.vstack((seg[:1], seg[:-1] + seg[1:], seg[-1:]))
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0]))
    return shape + d * normal


class MapRaster:
    """codes[row, col]: OFF_ROAD / ROAD / MARKING; pixel (0, 0) has its corner at `origin`.

    `marking_width` (metres) should be at least the cell size of the images that sample
    the raster, or thin markings alias into dots.
    """

    def __init__(
        self,
        net,
        resolution: float = 0.25,
        max_pixels: int = 8192,
        margin: float = 30.0,
        marking_width: float = 0.15,
        pitch: float = np.inf,
    ):
        # scenes: copies of `net` every `pitch` metres along x share this raster (lookups
        # take x modulo pitch); inf for one scene
        self.pitch = float(pitch)
        xmin, ymin, xmax, ymax = net.getBoundary()
        xmin, ymin, xmax, ymax = xmin - margin, ymin - margin, xmax + margin, ymax + margin
        resolution = max(resolution, (xmax - xmin) / max_pixels, (ymax - ymin) / max_pixels)
        self.resolution = resolution
        self.origin = complex(xmin, ymax)
        width = int(np.ceil((xmax - xmin) / resolution))
        height = int(np.ceil((ymax - ymin) / resolution))
        img = Image.new("L", (width, height), OFF_ROAD)
        draw = ImageDraw.Draw(img)
        to_px = lambda pts: [((x - xmin) / resolution, (ymax - y) / resolution) for x, y in pts]  # noqa: E731
        for node in net.getNodes():
            shape = node.getShape()
            if len(shape) >= 3:
                draw.polygon(to_px([p[:2] for p in shape]), fill=ROAD)
        lanes = [lane for edge in net.getEdges(withInternal=True) for lane in edge.getLanes()]
        for lane in lanes:
            pts = to_px([p[:2] for p in lane.getShape()])
            draw.line(pts, fill=ROAD, width=max(int(round(lane.getWidth() / resolution)), 1), joint="curve")
        marking = max(int(round(marking_width / resolution)), 1)
        for edge in net.getEdges(withInternal=False):
            for lane in edge.getLanes():
                shape = np.asarray([p[:2] for p in lane.getShape()], float)
                for side in (0.5, -0.5):
                    draw.line(to_px(_offset(shape, side * lane.getWidth())), fill=MARKING, width=marking)
        self.codes = np.asarray(img, np.uint8).copy()

    def scene_base(self, max_size: int):
        """(a copy of the whole map as a Pillow image at most max_size wide/high, its scale)."""
        cached = getattr(self, "_scene", None)
        if cached is None or cached[0] != max_size:
            img = Image.fromarray(self.rgb())
            scale = min(1.0, max_size / max(img.size))
            if scale < 1.0:
                img = img.resize(
                    (max(int(img.width * scale), 1), max(int(img.height * scale), 1)), Image.Resampling.BILINEAR
                )
            self._scene = cached = (max_size, img, scale)
        return cached[1].copy(), cached[2]

    def rgb(self) -> np.ndarray:
        """The whole map as an (H, W, 3) uint8 image."""
        return PALETTE[self.codes]

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """World (k, 2) metres -> (k, 2) pixel (col, row) coordinates."""
        return np.column_stack(
            ((xy[:, 0] - self.origin.real) / self.resolution, (self.origin.imag - xy[:, 1]) / self.resolution)
        )


def render_scene(raster: MapRaster, table, ego_rows: dict, max_size: int = 800) -> np.ndarray:
    """The whole scene as an (H, W, 3) uint8 image: the map, every vehicle as its box,
    egos in their colour with their ids. `ego_rows` maps ego ids to table rows."""
    base, scale = raster.scene_base(max_size)
    draw = ImageDraw.Draw(base)
    draw.fontmode = "1"  # crisp labels, no anti-aliasing
    ego_of_row = {row: vid for vid, row in ego_rows.items()}
    # box corners of every vehicle: centre +- half length along u +- half width across
    corners = np.array([0.5 + 0.5j, -0.5 + 0.5j, -0.5 - 0.5j, 0.5 - 0.5j])
    boxes = table.z[:, None] + table.u[:, None] * (
        table.length[:, None] * corners.real + 1j * table.width[:, None] * corners.imag
    )
    px_per_m = scale / raster.resolution
    for row in range(len(table.z)):
        pts = raster.to_pixels(np.column_stack((boxes[row].real, boxes[row].imag))) * scale
        colour = PALETTE[THIS_EGO if row in ego_of_row else BACKGROUND]
        draw.polygon([tuple(p) for p in pts], fill=tuple(int(c) for c in colour))
    for row, vid in ego_of_row.items():
        x, y = raster.to_pixels(np.array([[table.z[row].real, table.z[row].imag]]))[0] * scale
        draw.text((x + 2.5 * px_per_m + 2, y - 6), vid, fill=(255, 255, 255))
    return np.asarray(base, np.uint8).copy()
