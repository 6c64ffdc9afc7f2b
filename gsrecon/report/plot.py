"""What the report's figures share: :class:`Figure` (a PNG beside the page, its title and caption), the
matplotlib set-up (Agg, no display), saving, and rasters brought down to a picture's size."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gsrecon.core.io.atomic import atomic_path  # noqa: E402
from gsrecon.core.io.rasters import to_rgb8  # noqa: E402

MAX_PIXELS = 1600          # the longer side of a raster shown in a figure
SEMANTIC_RGB = {"RoofSurface": (0.80, 0.22, 0.16), "WallSurface": (0.90, 0.88, 0.82),
                "GroundSurface": (0.45, 0.45, 0.45)}


@dataclasses.dataclass(frozen=True)
class Figure:
    """A picture of the report: ``file`` (its name in the report's ``img/``), where it goes (``section``)."""

    section: str
    file: str
    title: str
    caption: str


def new_figure(w: float = 8.0, h: float = 6.0, **kw):
    return plt.subplots(figsize=(w, h), **kw)


def save(fig, out: pathlib.Path, name: str) -> str:
    """Write ``fig`` as ``out/NAME.png`` (atomically) and close it; returns the file name."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path.name


def thin(array: np.ndarray, limit: int = MAX_PIXELS) -> tuple[np.ndarray, int]:
    """Every k-th pixel of a raster so that its longer side is at most ``limit``; returns (array, k)."""
    k = max(1, math.ceil(max(array.shape[:2]) / limit))
    return array[::k, ::k], k


def extent(grid) -> list[float]:
    """The matplotlib extent (left, right, bottom, top) of a north-up raster grid."""
    return [grid.x0, grid.x0 + grid.width * grid.gsd_m, grid.y0 - grid.height * grid.gsd_m, grid.y0]


def as_rgb(array: np.ndarray) -> np.ndarray:
    """An orthophoto as a [H, W, 3] float image in [0, 1] (:func:`~gsrecon.core.io.rasters.to_rgb8`)."""
    return to_rgb8(array).astype(np.float32) / 255.0


def hillshade(z: np.ndarray, gsd_m: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """The hillshade of a height raster (NaN where it has no height), in [0, 1]."""
    filled = np.where(np.isfinite(z), z, np.nanmedian(z) if np.isfinite(z).any() else 0.0)
    dzdy, dzdx = np.gradient(filled, gsd_m)
    slope = np.arctan(np.hypot(dzdx, dzdy))
    aspect = np.arctan2(-dzdx, dzdy)
    az, alt = np.radians(360.0 - azimuth_deg + 90.0), np.radians(altitude_deg)
    shade = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    return np.where(np.isfinite(z), np.clip(shade, 0, 1), np.nan)


def polygon_rings(geom) -> list[np.ndarray]:
    """The exterior rings ([K, 2]) of a shapely polygon or multipolygon."""
    parts = getattr(geom, "geoms", [geom])
    return [np.asarray(p.exterior.coords)[:, :2] for p in parts if hasattr(p, "exterior")]
