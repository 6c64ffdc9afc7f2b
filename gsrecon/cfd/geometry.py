"""The geometry a CFD case is built around: the buildings' closed solids (CityJSON), the ground height under
them (a DTM) and the tree crowns, in the world frame and CRS of the run."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import shapely
import trimesh

from gsrecon.core.crs import parse_crs, read_sidecar
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json
from gsrecon.core.io.cityjson import read_cityjson, solid_to_trimesh
from gsrecon.core.io.rasters import read_geotiff


@dataclasses.dataclass
class Geometry:
    """Building meshes in the world frame (one per building, closed) and the ground height."""

    ids: list[str]
    meshes: list[trimesh.Trimesh]
    ground_z: float
    crs_wkt: str | None = None
    trees: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 5)))   # [T, 5]: x, y, r, z0, z1

    @property
    def tallest_m(self) -> float:
        return max(float(m.vertices[:, 2].max()) - self.ground_z for m in self.meshes)


def footprints(meshes: list[trimesh.Trimesh]) -> list:
    """Each mesh's footprint: the convex hull of its vertices in x, y (shapely polygons)."""
    return [shapely.MultiPoint([tuple(p) for p in m.vertices[:, :2]]).convex_hull for m in meshes]


def load_geometry(path, *, dtm=None, trees=None) -> Geometry:
    """The buildings of a CityJSON file (or of the ``buildings.city.json`` in a folder), each checked to be
    a closed solid, and the ground height: the median of the DTM (a GeoTIFF) under their footprints, else
    their lowest vertex. An open solid, or a building outside the DTM, is an error naming it."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "buildings.city.json"
    if not path.is_file():
        raise InputDataError(f"{path}: no such CityJSON file (give the buildings stage's folder or its "
                             f"buildings.city.json)")
    solids = read_cityjson(path)
    if not solids:
        raise InputDataError(f"{path}: no building with a Solid geometry")
    meshes = []
    for s in solids:
        m = solid_to_trimesh(s)
        if not m.is_watertight or m.volume <= 0:
            raise InputDataError(f"{path}: building {s.id} is not a closed solid ({len(m.faces)} triangles, "
                                 f"watertight {m.is_watertight}); snappyHexMesh needs closed buildings")
        meshes.append(m)
    ref = read_json(path).get("metadata", {}).get("referenceSystem")
    crs_wkt = None
    if ref:
        crs_wkt = parse_crs(f"EPSG:{str(ref).rstrip('/').split('/')[-1]}", str(path)).to_wkt()
    elif read_sidecar(path.with_name("buildings.stl")) is not None:     # a CRS without an EPSG code
        crs_wkt = read_sidecar(path.with_name("buildings.stl")).to_wkt()
    allv = np.concatenate([m.vertices for m in meshes])
    ground = float(allv[:, 2].min())
    if dtm is not None:
        ground = _dtm_ground(dtm, solids, meshes)
    crowns = read_trees(trees) if trees is not None else np.zeros((0, 5))
    return Geometry([s.id for s in solids], meshes, ground, crs_wkt, crowns)


def _dtm_ground(dtm, solids, meshes) -> float:
    r = read_geotiff(dtm)
    z = np.asarray(r.array, dtype=np.float64)
    heights = []
    for s, m in zip(solids, meshes):
        col, row, inside = r.grid.world_to_index(m.vertices[:, 0], m.vertices[:, 1])
        if not inside.all():
            xmin, ymin, xmax, ymax = r.grid.bounds
            raise InputDataError(f"{dtm}: building {s.id} lies outside the terrain (the DTM covers x "
                                 f"{xmin:.1f}..{xmax:.1f}, y {ymin:.1f}..{ymax:.1f})")
        heights.append(z[row, col])
    h = np.concatenate(heights)
    h = h[np.isfinite(h)]
    if len(h) == 0:
        raise InputDataError(f"{dtm}: no terrain height under the buildings (all nodata)")
    return float(np.median(h))


def read_trees(path) -> np.ndarray:
    """Tree crowns [T, 5] (x, y, radius, bottom z, top z) of a trees.json (``gsrecon synth``'s truth layout:
    ``crown_center`` and ``crown_radii_m`` per tree)."""
    doc = read_json(path)
    rows = []
    for t in doc.get("trees", []):
        try:
            (x, y, z), (rx, ry, rz) = t["crown_center"], t["crown_radii_m"]
        except (KeyError, TypeError, ValueError):
            raise InputDataError(f"{path}: tree {t.get('id', len(rows))} needs crown_center [x, y, z] and "
                                 f"crown_radii_m [rx, ry, rz]") from None
        rows.append((x, y, 0.5 * (rx + ry), z - rz, z + rz))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 5)
