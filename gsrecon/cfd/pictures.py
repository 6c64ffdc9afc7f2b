"""Pictures of the wind at pedestrian level (Pillow): the speed-ratio raster in colour, and the comfort
categories of the monitoring points over the buildings or an orthophoto. North up, one raster cell per ``scale`` x ``scale`` pixels."""

from __future__ import annotations

import pathlib

import numpy as np
from PIL import Image, ImageDraw

from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import atomic_path
from gsrecon.core.io.rasters import sample_nearest, to_rgb8

# a perceptual ramp (dark blue -> teal -> green -> yellow), linearly interpolated between its stops
RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
NODATA_RGB = (225, 225, 225)
CATEGORY_RGB = {"I": (26, 150, 65), "II": (166, 217, 106), "III": (255, 255, 191), "IV": (253, 174, 97),
                "V": (215, 25, 28), "A": (26, 150, 65), "B": (166, 217, 106), "C": (255, 255, 191),
                "D": (253, 174, 97), "E": (215, 25, 28)}


def colour_ramp(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB uint8 [H, W, 3] of ``values`` on the ramp from ``lo`` to ``hi``; NaN in light grey."""
    v = np.asarray(values, dtype=np.float64)
    t = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1) * (len(RAMP) - 1)
    i = np.minimum(np.floor(np.nan_to_num(t)).astype(int), len(RAMP) - 2)
    f = (np.nan_to_num(t) - i)[..., None]
    rgb = RAMP[i] * (1 - f) + RAMP[i + 1] * f
    rgb[~np.isfinite(v)] = NODATA_RGB
    return np.round(rgb).astype(np.uint8)


def ratio_picture(values: np.ndarray, path, *, lo: float = 0.0, hi: float | None = None, scale: int = 4) -> None:
    """The speed-ratio raster ``values`` [H, W] as a PNG (``hi``: the largest finite value by default)."""
    hi = float(np.nanmax(values)) if hi is None else hi
    img = Image.fromarray(colour_ramp(values, lo, hi)).resize((values.shape[1] * scale, values.shape[0] * scale),
                                                              Image.NEAREST)
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")


def sample_rgb(raster, grid: RasterGrid, scale: int) -> np.ndarray:
    """An orthophoto (a :class:`~gsrecon.core.io.rasters.Raster` in the grid's CRS) sampled (nearest) at the
    pixel centres of ``grid`` drawn ``scale`` x ``scale``; white where it has no pixel."""
    fine = RasterGrid(grid.x0, grid.y0, grid.gsd_m / scale, grid.width * scale, grid.height * scale)
    values, inside = sample_nearest(raster, *fine.centres())
    out = np.full((*inside.shape, 3), 255, np.uint8)
    out[inside] = to_rgb8(values[:, None])[:, 0]
    return out


def comfort_picture(xy: np.ndarray, categories, grid: RasterGrid, path, *, footprints=(), scale: int = 4,
                    background=None) -> None:
    """The monitoring points ``xy`` [P, 2] (world) as discs coloured by category, with the buildings'
    ``footprints`` (shapely polygons) in grey on white, or outlined over the orthophoto ``background``."""
    if background is not None:
        img = Image.fromarray(sample_rgb(background, grid, scale))
    else:
        img = Image.new("RGB", (grid.width * scale, grid.height * scale), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    for poly in footprints:
        c, w = grid.world_to_pixel(*np.asarray(poly.exterior.coords).T)
        ring = [(float(a), float(b)) for a, b in zip((c + 0.5) * scale, (w + 0.5) * scale)]
        if background is not None:
            draw.polygon(ring, outline=(20, 20, 20), width=2)
        else:
            draw.polygon(ring, fill=(150, 150, 150))
    col, row = grid.world_to_pixel(xy[:, 0], xy[:, 1])
    r = max(2, scale)
    for c, w, cat in zip((np.asarray(col) + 0.5) * scale, (np.asarray(row) + 0.5) * scale, categories):
        draw.ellipse([c - r, w - r, c + r, w + r], fill=CATEGORY_RGB.get(str(cat), (0, 0, 0)), outline=(0, 0, 0))
    path = pathlib.Path(path)
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
