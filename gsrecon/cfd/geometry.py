"""The geometry a CFD case is built around: the buildings' closed solids (CityJSON or a mesh file), the
ground under them (a DTM) and the tree crowns, in the world frame and CRS of the run."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import shapely
import trimesh
from scipy import ndimage

from gsrecon.core.crs import parse_crs, read_sidecar
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json, write_json
from gsrecon.core.io.cityjson import read_cityjson, solid_to_trimesh
from gsrecon.core.io.rasters import Raster, read_geotiff, sample_nearest


@dataclasses.dataclass
class Geometry:
    """Building meshes in the world frame (one per building, closed), the ground height, the tree crowns and
    the terrain (a DTM raster) where given."""

    ids: list[str]
    meshes: list[trimesh.Trimesh]
    ground_z: float
    crs_wkt: str | None = None
    trees: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 5)))   # [T, 5]: x, y, r, z0, z1
    dtm: Raster | None = None           # the terrain, when a DTM was given

    @property
    def tallest_m(self) -> float:
        return max(float(m.vertices[:, 2].max()) - self.ground_z for m in self.meshes)


def footprints(meshes: list[trimesh.Trimesh]) -> list:
    """Each mesh's footprint: the convex hull of its vertices in x, y (shapely polygons)."""
    return [shapely.MultiPoint([tuple(p) for p in m.vertices[:, :2]]).convex_hull for m in meshes]


MESH_SUFFIXES = (".stl", ".obj", ".ply")


def load_geometry(path, *, dtm=None, trees=None) -> Geometry:
    """The buildings of a CityJSON file (or of the ``buildings.city.json`` in a folder), or of a mesh file
    (STL, OBJ, PLY: each connected body one building, ids ``b0001``…, the CRS from its ``.prj`` sidecar),
    each checked to be a closed solid, and the ground height: the median of the DTM (a GeoTIFF) under
    them, else their lowest vertex. An open solid, or a building outside the DTM, is an error naming it."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "buildings.city.json"
    if not path.is_file():
        raise InputDataError(f"{path}: no such CityJSON or mesh file (give the buildings stage's folder, its "
                             f"buildings.city.json, or an STL/OBJ/PLY of closed solids)")
    if path.suffix.lower() in MESH_SUFFIXES:
        ids, meshes, crs = _mesh_buildings(path)
        crs_wkt = crs.to_wkt() if crs is not None else None
    else:
        solids = read_cityjson(path)
        if not solids:
            raise InputDataError(f"{path}: no building with a Solid geometry")
        ids, meshes = [s.id for s in solids], [solid_to_trimesh(s) for s in solids]
        ref = read_json(path).get("metadata", {}).get("referenceSystem")
        crs_wkt = None
        if ref:
            crs_wkt = parse_crs(f"EPSG:{str(ref).rstrip('/').split('/')[-1]}", str(path)).to_wkt()
        elif read_sidecar(path.with_name("buildings.stl")) is not None:     # a CRS without an EPSG code
            crs_wkt = read_sidecar(path.with_name("buildings.stl")).to_wkt()
    for bid, m in zip(ids, meshes):
        if not m.is_watertight or m.volume <= 0:
            raise InputDataError(f"{path}: building {bid} is not a closed solid ({len(m.faces)} triangles, "
                                 f"watertight {m.is_watertight}); snappyHexMesh needs closed buildings")
    allv = np.concatenate([m.vertices for m in meshes])
    ground = float(allv[:, 2].min())
    terrain = None
    if dtm is not None:
        terrain = read_geotiff(dtm)
        ground = _dtm_ground(dtm, terrain, ids, meshes)
    crowns = read_trees(trees) if trees is not None else np.zeros((0, 5))
    return Geometry(ids, meshes, ground, crs_wkt, crowns, terrain)


def _mesh_buildings(path: pathlib.Path):
    """The connected bodies of a mesh file as buildings, and the file's CRS (its sidecar)."""
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:                      # trimesh raises many kinds on a broken file
        raise InputDataError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputDataError(f"{path}: the file holds no triangles")
    bodies = mesh.split(only_watertight=False, repair=False)     # trimesh would otherwise fill holes
    bodies = sorted(bodies, key=lambda b: (float(b.bounds[0, 0]), float(b.bounds[0, 1])))
    return [f"b{i + 1:04d}" for i in range(len(bodies))], list(bodies), read_sidecar(path)


def _dtm_ground(dtm, r: Raster, ids, meshes) -> float:
    z = np.asarray(r.array, dtype=np.float64)
    heights = []
    for bid, m in zip(ids, meshes):
        col, row, inside = r.grid.world_to_index(m.vertices[:, 0], m.vertices[:, 1])
        if not inside.all():
            xmin, ymin, xmax, ymax = r.grid.bounds
            raise InputDataError(f"{dtm}: building {bid} lies outside the terrain (the DTM covers x "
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


CROWN_BASE = 0.35          # the crown starts at this share of the tree's height above the ground


def crowns_from_mask(mask, dsm, dtm, *, min_area_m2: float = 4.0, min_height_m: float = 2.0) -> np.ndarray:
    """Tree crowns [T, 5] (x, y, radius, bottom z, top z) of a tree mask (a
    :class:`~gsrecon.core.io.rasters.Raster`, trees > 0): each connected patch of at least ``min_area_m2``
    becomes one crown at its centroid with the radius of a disc of its area, its top the 95th percentile
    of the DSM over the patch, its ground the DTM's median there, and its base :data:`CROWN_BASE` of the
    height up; a patch lower than ``min_height_m`` above the ground (a hedge, a lawn taken for trees) is
    left out. Rasters are read where they cover the patch (nearest pixel) in one CRS. Touching crowns
    make one patch: its cylinder has their area."""
    m = np.asarray(mask.array)
    m = (m[..., 0] if m.ndim == 3 else m) > 0
    if mask.valid is not None:
        m &= mask.valid
    labels, n = ndimage.label(m)
    if n == 0:
        return np.zeros((0, 5))
    g = mask.grid
    rows = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        r, c = np.nonzero(labels[sl] == k)
        area = len(r) * g.gsd_m ** 2
        if area < min_area_m2:
            continue
        x = g.x0 + (c + sl[1].start + 0.5) * g.gsd_m
        y = g.y0 - (r + sl[0].start + 0.5) * g.gsd_m
        top, _ = sample_nearest(dsm, x, y)
        ground, _ = sample_nearest(dtm, x, y)
        top, ground = top[np.isfinite(top)], ground[np.isfinite(ground)]
        if len(top) == 0 or len(ground) == 0:
            continue
        z_top, z_ground = float(np.percentile(top, 95)), float(np.median(ground))
        if z_top - z_ground < min_height_m:
            continue
        rows.append((float(x.mean()), float(y.mean()), float(np.sqrt(area / np.pi)),
                     z_ground + CROWN_BASE * (z_top - z_ground), z_top))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 5)


def write_trees(path, crowns: np.ndarray, *, source: str = "") -> None:
    """Crowns [T, 5] as a trees.json that :func:`read_trees` reads back (the synthetic town's layout: an
    ellipsoid of radii (r, r, half the crown's depth) about the crown's centre)."""
    trees = [{"id": f"t{i + 1:04d}", "crown_center": [x, y, 0.5 * (z0 + z1)],
              "crown_radii_m": [r, r, 0.5 * (z1 - z0)]} for i, (x, y, r, z0, z1) in enumerate(crowns.tolist())]
    write_json(path, {"source": source, "trees": trees})
