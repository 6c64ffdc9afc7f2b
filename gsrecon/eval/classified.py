"""Building models against a classified cloud (ASPRS classes: 2 ground, 3–5 vegetation, 6 building), the
reference a real survey gives where there are no true solids. The reference building points are the class-6
points standing ``min_height_m`` above a DTM of the class-2 points (the file's own ground, independent of
the ground filter that made the models). Measures, all from the file's classes:

- ``recall``: the share of reference building points inside the modelled footprints;
- ``vegetation_area_share``: the share of the modelled footprints' area (``cell_m`` cells holding points
  above ``min_height_m``) that is vegetation: cells whose tall points are mostly vegetation and none of
  them building (a crown over a roof leaves roof points in its cells): false buildings;
- ``distance_median_m`` / ``distance_p90_m``: reference points inside a model to that model's surface;
- ``roof_error_p90_median_m``: per model, the 90th percentile of the vertical distance from its reference
  points to its roof (straight down from above); the median over the models.
"""

from __future__ import annotations

import pathlib

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import read_json, require_file
from gsrecon.core.io.cityjson import read_cityjson, solid_to_trimesh

GROUND, BUILDING, VEGETATION = (2,), (6,), (3, 4, 5)


def class_heights(xyz: np.ndarray, classes: np.ndarray, cell_m: float = 1.0) -> np.ndarray:
    """Height above a DTM of the class-2 points (their median per ``cell_m`` cell, gaps filled)."""
    from gsrecon.geom import raster as R

    g = np.isin(classes, GROUND)
    if g.sum() < 3:
        raise InputDataError("the cloud has fewer than 3 ground (class 2) points: it cannot be a reference")
    x0, y0 = xyz[:, :2].min(axis=0)
    x1, y1 = xyz[:, :2].max(axis=0)
    grid = RasterGrid.covering(x0, y0, x1, y1, cell_m)
    dtm = R.cell_median(grid, xyz[g, :2], xyz[g, 2])
    return xyz[:, 2] - R.sample_bilinear(R.fill_smooth(dtm), grid, xyz[:, :2])


def score_against_classes(buildings_dir, xyz: np.ndarray, classes: np.ndarray, *, min_height_m: float = 2.5,
                          cell_m: float = 0.5) -> dict:
    """The measures of this module for the models in ``buildings_dir`` (as ``gsrecon buildings`` writes
    them) against the points ``xyz`` with their ASPRS ``classes``."""
    import shapely

    from gsrecon.eval.buildings import _raycasting, _top_z

    buildings_dir = pathlib.Path(buildings_dir)
    classes = np.asarray(classes)
    if len(classes) != len(xyz):
        raise InputDataError(f"{len(xyz)} points but {len(classes)} classes")
    if not np.isin(classes, BUILDING).any():
        raise InputDataError("the cloud has no building (class 6) points: it cannot be a reference")
    h = class_heights(xyz, classes)
    tall = h >= min_height_m
    ref = tall & np.isin(classes, BUILDING)
    veg = tall & np.isin(classes, VEGETATION)
    fps = read_json(require_file(buildings_dir / "footprints.geojson"))
    models = {f["properties"]["id"]: shapely.geometry.shape(f["geometry"]) for f in fps.get("features", [])
              if f.get("geometry") and f["properties"].get("model", f["properties"].get("status") == "ok")}
    solids = {b.id: b for b in read_cityjson(require_file(buildings_dir / "buildings.city.json"))}
    union = shapely.union_all(list(models.values())) if models else shapely.Polygon()
    inside = np.zeros(len(xyz), dtype=bool)
    cand = np.flatnonzero(tall)
    inside[cand] = shapely.contains_xy(union, xyz[cand, 0], xyz[cand, 1])
    # footprint cells holding tall points, and which of them are mostly vegetation
    keys = np.floor(xyz[inside, :2] / cell_m).astype(np.int64)
    _, cell, n = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cell = cell.ravel()
    veg_share = np.bincount(cell, weights=veg[inside].astype(float), minlength=len(n)) / n
    has_building = np.bincount(cell, weights=ref[inside].astype(float), minlength=len(n)) > 0
    dist, roof_p90 = [], []
    origin = xyz.min(axis=0)
    for bid, poly in models.items():
        if bid not in solids:
            continue
        idx = np.flatnonzero(ref & inside)
        idx = idx[shapely.contains_xy(poly, xyz[idx, 0], xyz[idx, 1])]
        if len(idx) == 0:
            continue
        try:
            mesh = solid_to_trimesh(solids[bid])
        except InputDataError:
            continue
        scene = _raycasting(mesh, origin)          # open3d works in float32: coordinates near the origin
        import open3d as o3d

        local = (xyz[idx] - origin).astype(np.float32)
        dist.append(scene.compute_distance(o3d.core.Tensor(local)).numpy().astype(np.float64))
        top = _top_z(scene, local[:, :2], float(mesh.bounds[1][2] - origin[2]) + 1.0)
        dz = np.abs(local[:, 2] - top)
        dz = dz[np.isfinite(dz)]
        if len(dz):
            roof_p90.append(float(np.percentile(dz, 90)))
    d = np.concatenate(dist) if dist else np.zeros(0)
    return {"reference_points": int(ref.sum()), "models": len(models),
            "recall": float(inside[ref].mean()) if ref.any() else None,
            "vegetation_area_share": float(((veg_share > 0.5) & ~has_building).mean()) if len(n) else 0.0,
            "modelled_area_m2": float(union.area),
            "distance_median_m": float(np.median(d)) if len(d) else None,
            "distance_p90_m": float(np.percentile(d, 90)) if len(d) else None,
            "roof_error_p90_median_m": float(np.median(roof_p90)) if roof_p90 else None,
            "min_height_m": min_height_m, "cell_m": cell_m}
