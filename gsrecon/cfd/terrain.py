"""The terrain of a CFD case: the DTM's relief under the buildings, blended to flat ground towards the
domain's edges, as the shape of the mesh's ground.

The blockMesh background is made terrain-following: after blockMesh, every point moves up by the
terrain's height h(x, y) times (1 - z / z_top), so the ground patch lies on the terrain, the top stays
flat and the cells keep their layers (:func:`follow_terrain`). h is the DTM (bilinear between its pixel
centres, gaps filled from their nearest pixel) minus the case's ground height, at the background's
vertices; inside the densified cylinder (radius R) it is the DTM's, beyond it a cosine takes it to 0 over
``terrain_blend_h`` H, so the inlet, the outlet and the sides stand on flat ground and the log-law inflow
(whose z counts from z = 0) stays the ABL the guidelines ask for. The relief is resolved at the
background cell: snappyHexMesh's refinement splits the terrain-following cells without adding relief.

The buildings' bases are sunk below the terrain under them (:func:`sink_bases`), so no gap of air opens
under a building whose base stands above the ground around it.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import re

import numpy as np
import trimesh
from scipy import ndimage

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import atomic_path

log = logging.getLogger(__name__)


@dataclasses.dataclass
class TerrainGrid:
    """Terrain heights (m above the case's ground, z = 0) at the nodes of a regular grid in the case frame:
    ``heights[j, i]`` at x = x0 + i dx, y = y0 + j dy."""

    x0: float
    y0: float
    dx: float
    dy: float
    heights: np.ndarray

    def at(self, x, y) -> np.ndarray:
        """Bilinear heights at case-frame points (clamped to the grid's edge beyond it)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        i = np.clip((x - self.x0) / self.dx, 0, self.heights.shape[1] - 1)
        j = np.clip((y - self.y0) / self.dy, 0, self.heights.shape[0] - 1)
        return ndimage.map_coordinates(self.heights, [j.ravel(), i.ravel()], order=1, mode="nearest").reshape(x.shape)

    @property
    def relief_m(self) -> float:
        return float(np.ptp(self.heights)) if self.heights.size else 0.0

    def save(self, path) -> None:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, origin=[self.x0, self.y0], step=[self.dx, self.dy], heights=self.heights)

    @classmethod
    def load(cls, path) -> "TerrainGrid":
        d = np.load(path)
        return cls(*map(float, d["origin"]), *map(float, d["step"]), d["heights"])


class DtmSampler:
    """The DTM's bilinear height at world points (``dtm``: a :class:`~gsrecon.core.io.rasters.Raster`):
    pixel centres as nodes, NaN/nodata pixels filled from their nearest valid pixel, the edge's values
    beyond the raster."""

    def __init__(self, dtm):
        z = np.asarray(dtm.array, np.float64)
        z = z[..., 0] if z.ndim == 3 else z
        bad = ~np.isfinite(z)
        if dtm.valid is not None:
            bad |= ~np.asarray(dtm.valid, bool)
        if bad.all():
            raise InputDataError("the DTM holds no valid height")
        if bad.any():
            idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
            z = z[tuple(idx)]
        self.z, self.grid = z, dtm.grid

    def __call__(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        g = self.grid
        col = (x - g.x0) / g.gsd_m - 0.5
        row = (g.y0 - y) / g.gsd_m - 0.5
        return ndimage.map_coordinates(self.z, [row.ravel(), col.ravel()], order=1, mode="nearest").reshape(x.shape)

    def covers(self, x, y) -> np.ndarray:
        xmin, ymin, xmax, ymax = self.grid.bounds
        x, y = np.asarray(x), np.asarray(y)
        return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)


def blend(rho, inner_m: float, width_m: float) -> np.ndarray:
    """1 inside ``inner_m`` of the centre, a cosine down to 0 over ``width_m``, 0 beyond."""
    t = np.clip((np.asarray(rho, np.float64) - inner_m) / width_m, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * t))


def case_terrain(sample: DtmSampler, R: np.ndarray, centre: np.ndarray, *, x, y, n: tuple[int, int], inner_m: float,
                 width_m: float) -> TerrainGrid:
    """The terrain at the background's vertices (``n`` = (nx, ny) cells over ``x`` and ``y``, the case
    frame of rotation ``R`` about the world point ``centre``): ``sample`` (world x, y -> height) minus the
    ground height ``centre[2]``, blended to 0 beyond ``inner_m`` of the origin over ``width_m``."""
    xs = np.linspace(x[0], x[1], n[0] + 1)
    ys = np.linspace(y[0], y[1], n[1] + 1)
    X, Y = np.meshgrid(xs, ys)
    world = np.column_stack([X.ravel(), Y.ravel()]) @ R + centre[:2]       # R.T maps world -> case
    h = (sample(world[:, 0], world[:, 1]) - centre[2]).reshape(X.shape)
    w = blend(np.hypot(X, Y), inner_m, width_m)
    zone = w.ravel() > 0
    covered = sample.covers(world[zone, 0], world[zone, 1]).mean() if zone.any() else 1.0
    if covered < 0.99:
        log.warning("cfd: the DTM covers %.0f %% of the terrain the case follows (the densified zone and its "
                    "blend); beyond its edge the terrain repeats the edge's heights", 100 * covered)
    h *= w
    return TerrainGrid(float(xs[0]), float(ys[0]), float(xs[1] - xs[0]) if n[0] else 1.0,
                       float(ys[1] - ys[0]) if n[1] else 1.0, h)


def sink_bases(meshes: list[trimesh.Trimesh], ground, depth_m: float) -> list[trimesh.Trimesh]:
    """The buildings (case frame) with their base vertices (within 5 cm of their lowest) moved down to
    ``depth_m`` below the lowest ground under them (``ground(x, y)``: heights, at the vertices and on a
    1 m grid over the footprint's box), where that is lower than the base already is."""
    out = []
    for m in meshes:
        v = m.vertices.copy()
        base = v[:, 2] <= v[:, 2].min() + 0.05
        lo, hi = v[:, :2].min(0), v[:, :2].max(0)
        gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1.0, 1.0), np.arange(lo[1], hi[1] + 1.0, 1.0))
        px = np.concatenate([v[:, 0], gx.ravel()])
        py = np.concatenate([v[:, 1], gy.ravel()])
        floor = float(np.min(ground(px, py))) - depth_m
        v[base, 2] = np.minimum(v[base, 2], floor)
        out.append(trimesh.Trimesh(v, m.faces, process=False))
    return out


def read_points(path) -> tuple[str, np.ndarray]:
    """An OpenFOAM ASCII ``points`` file: its header (up to the count) and the points [N, 3]."""
    text = pathlib.Path(path).read_bytes()
    m = re.search(rb"\n(\d+)\s*\n\(", text)
    if m is None:
        raise InputDataError(f"{path}: not an ASCII OpenFOAM points file (set writeFormat ascii)")
    n = int(m.group(1))
    end = text.rfind(b")")
    values = np.array(text[m.end():end].translate(None, b"()").split(), dtype=np.float64)
    if values.size != 3 * n:
        raise InputDataError(f"{path}: {n} points announced, {values.size / 3:g} read")
    return text[:m.start() + 1].decode(), values.reshape(n, 3)


def write_points(path, header: str, pts: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(header)
            fh.write(f"{len(pts)}\n(\n")
            np.savetxt(fh, pts, fmt="(%.9g %.9g %.9g)")
            fh.write(")\n")


def follow_terrain(case) -> int:
    """Move the blockMesh background of ``case`` onto its terrain (``terrain.npz``): z += h(x, y) (1 -
    z / z_top). Returns the number of points moved."""
    case = pathlib.Path(case)
    grid = TerrainGrid.load(case / "terrain.npz")
    path = case / "constant/polyMesh/points"
    header, pts = read_points(path)
    top = float(pts[:, 2].max())
    h = grid.at(pts[:, 0], pts[:, 1])
    pts[:, 2] += h * (1.0 - pts[:, 2] / top)
    write_points(path, header, pts)
    return int((np.abs(h) > 1e-9).sum())


def terrain_mesh(grid: TerrainGrid) -> trimesh.Trimesh:
    """The terrain grid as a triangulated surface (case frame)."""
    ny, nx = grid.heights.shape
    X, Y = np.meshgrid(grid.x0 + grid.dx * np.arange(nx), grid.y0 + grid.dy * np.arange(ny))
    v = np.column_stack([X.ravel(), Y.ravel(), grid.heights.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(v, faces, process=False)
