"""Coordinate frames: the one place world <-> pixel mappings are defined.

Cameras follow OpenCV: +x right, +y down, +z forward. ``viewmat`` is the 4x4
world->camera transform, ``K`` the 3x3 intrinsics, and pixel (u, v) has its centre at
(u + 0.5, v + 0.5): a point projecting to (0.5, 0.5) lies in the centre of the top-left
pixel.

Rasters (orthophotos, DSMs, masks) are north-up with a GeoTIFF-style affine transform:
pixel (col, row) has its centre at (x0 + (col + 0.5) * gsd, y0 - (row + 0.5) * gsd),
with (x0, y0) the top-left corner of the top-left pixel.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import InputDataError, check_shape


@dataclasses.dataclass(frozen=True)
class RasterGrid:
    """A north-up raster: top-left corner ``(x0, y0)`` in metres, square pixels of ``gsd_m``."""

    x0: float
    y0: float
    gsd_m: float
    width: int
    height: int

    def __post_init__(self):
        if not (self.gsd_m > 0 and math.isfinite(self.gsd_m)):
            raise InputDataError(f"raster gsd_m must be a positive number, got {self.gsd_m}")
        if self.width < 1 or self.height < 1:
            raise InputDataError(f"raster size must be at least 1x1, got {self.width}x{self.height}")

    @classmethod
    def covering(cls, xmin: float, ymin: float, xmax: float, ymax: float, gsd_m: float) -> "RasterGrid":
        """The smallest grid with pixel edges on multiples of ``gsd_m`` that covers the box."""
        x0 = math.floor(xmin / gsd_m) * gsd_m
        y0 = math.ceil(ymax / gsd_m) * gsd_m
        width = max(1, int(math.ceil((xmax - x0) / gsd_m - 1e-9)))
        height = max(1, int(math.ceil((y0 - ymin) / gsd_m - 1e-9)))
        return cls(x0=x0, y0=y0, gsd_m=gsd_m, width=width, height=height)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the raster's outer edges."""
        return (self.x0, self.y0 - self.height * self.gsd_m, self.x0 + self.width * self.gsd_m, self.y0)

    def pixel_to_world(self, col, row):
        """Centre of pixel (col, row) -> (x, y). Accepts scalars or arrays (fractional allowed)."""
        col = np.asarray(col, dtype=np.float64)
        row = np.asarray(row, dtype=np.float64)
        return self.x0 + (col + 0.5) * self.gsd_m, self.y0 - (row + 0.5) * self.gsd_m

    def world_to_pixel(self, x, y):
        """(x, y) -> fractional (col, row) such that pixel centres map to integers."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return (x - self.x0) / self.gsd_m - 0.5, (self.y0 - y) / self.gsd_m - 0.5

    def world_to_index(self, x, y):
        """(x, y) -> integer (col, row) of the pixel containing the point, and an in-raster mask."""
        c, r = self.world_to_pixel(x, y)
        col = np.floor(c + 0.5).astype(np.int64)
        row = np.floor(r + 0.5).astype(np.int64)
        inside = (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        return col, row, inside

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of every pixel centre, each [height, width]."""
        cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return self.pixel_to_world(cols, rows)

    def to_json(self) -> dict:
        return {"gsd_m": self.gsd_m, "x0": self.x0, "y0": self.y0, "width": self.width, "height": self.height}

    @classmethod
    def from_json(cls, d: dict, source: str = "raster metadata") -> "RasterGrid":
        try:
            return cls(x0=float(d["x0"]), y0=float(d["y0"]), gsd_m=float(d["gsd_m"]),
                       width=int(d["width"]), height=int(d["height"]))
        except KeyError as e:
            raise InputDataError(f"{source}: missing key {e.args[0]!r}") from None


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole intrinsics (pixel-centre convention: cx = width / 2 is the image centre)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World->camera 4x4 (OpenCV axes) of a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear upwards in the image; it must not be
    parallel to the viewing direction.
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    n = np.linalg.norm(right)
    if n < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    right /= n
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    viewmat = np.eye(4)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = -R @ eye
    return viewmat


def camera_center(viewmat) -> np.ndarray:
    """Camera centre in world coordinates of a world->camera 4x4."""
    viewmat = np.asarray(viewmat, dtype=np.float64)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return -R.T @ t


def project(points, viewmat, K):
    """Project world points [N, 3] -> (uv [N, 2] in the pixel-centre convention, depth z [N])."""
    points = np.asarray(points, dtype=np.float64)
    check_shape("points", points, (None, 3))
    viewmat = np.asarray(viewmat, dtype=np.float64)
    cam = points @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = cam @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def pixel_rays(viewmat, K, width: int, height: int, supersample: int = 1):
    """World-space ray origins and unit directions through pixel (sub-)centres.

    Returns ``(origins [H*s, W*s, 3], directions [H*s, W*s, 3])`` for ``supersample`` s;
    sample (i, j) of pixel (u, v) sits at (u + (i + 0.5) / s, v + (j + 0.5) / s).
    """
    s = int(supersample)
    us = (np.arange(width * s) + 0.5) / s
    vs = (np.arange(height * s) + 0.5) / s
    uu, vv = np.meshgrid(us, vs)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    cam_dirs = pix @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    viewmat = np.asarray(viewmat, dtype=np.float64)
    R = viewmat[:3, :3]
    dirs = cam_dirs @ R  # camera->world rotation is R^T; row-vector form: d_w = d_c @ R
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = np.broadcast_to(camera_center(viewmat), dirs.shape)
    return origins, dirs
