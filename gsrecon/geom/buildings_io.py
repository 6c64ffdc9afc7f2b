"""The buildings stage's files: CityJSON, OBJ, STL, footprints GeoJSON, ``planes.json`` and the report."""

from __future__ import annotations

import pathlib
import re

import numpy as np
import shapely
import trimesh

from gsrecon.core.config import to_dict
from gsrecon.core.crs import cityjson_reference, write_sidecar
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io import write_json
from gsrecon.core.io.atomic import atomic_path
from gsrecon.core.io.cityjson import BuildingSolid, face_normal, solid_to_trimesh, triangulate_face, write_cityjson
from gsrecon.core.io.rasters import write_geotiff
from gsrecon.geom import candidates as C
from gsrecon.geom.buildings import BuildingsConfig, BuildingsResult


SAME_PLANE_M = 5e-3   # two roof faces are one plane where each one's vertices lie this close to the other's,
TOUCH_M = 5e-3        # and touch where they share a vertex or two of their vertices lie this close: on the
# file's 1 mm grid the faces of one plane tilt apart by a few hundredths of a degree, and where lines of the
# partition cross almost at one point the pieces of a plane meet at two nodes a millimetre or two apart


def _join_rings(rings: list[list[int]], V: np.ndarray, touch_m: float = TOUCH_M) -> list[int]:
    """One ring through rings that touch (a shared vertex, or two within ``touch_m``), joined at a shared or
    closest vertex pair each (a figure of eight where two pieces of one plane touch at a point, as the ground
    truth's faces are)."""
    out, rest = list(rings[0]), [list(r) for r in rings[1:]]
    while rest:
        for k, r in enumerate(rest):
            pair = _touching(out, r, V, touch_m)
            if pair is not None:
                i, j = out.index(pair[0]), r.index(pair[1])
                out = out[i:] + out[:i] + ([] if pair[0] == pair[1] else [pair[0]]) + r[j:] + r[:j]
                if pair[0] != pair[1]:
                    out.append(pair[1])
                rest.pop(k)
                break
        else:
            raise ValueError("rings share no vertex")
    return out


def _touching(a: list[int], b: list[int], V: np.ndarray, touch_m: float) -> tuple[int, int] | None:
    """The vertex pair where rings ``a`` and ``b`` touch: their lowest shared vertex, else their closest two
    vertices if within ``touch_m``; None where they do not touch."""
    shared = set(a) & set(b)
    if shared:
        v = min(shared)
        return v, v
    d = np.linalg.norm(V[a][:, None, :] - V[b][None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return (a[i], b[j]) if d[i, j] <= touch_m else None


def roof_planes_of(solid: BuildingSolid, building_id: str, n_points: int) -> list[dict]:
    """The roof planes of a solid in the ``planes.json`` format: its roof faces, where pieces of one plane
    (:data:`SAME_PLANE_M`) touch at a vertex (two halves of a main roof split by a wing's ridge end; within
    :data:`TOUCH_M`) joined into one plane, as the ground truth has them."""
    V = solid.vertices
    faces = []
    for f, sem in zip(solid.faces, solid.semantics):
        if sem == "RoofSurface":
            n = face_normal(V[f[0]])
            area = sum(0.5 * float(np.linalg.norm(np.cross(V[b] - V[a], V[c] - V[a])))
                       for a, b, c in triangulate_face(V, f))
            faces.append((f[0], n, float(-(n @ V[f[0]].mean(axis=0))), area))
    parent = list(range(len(faces)))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    def on(ra, nb, db):          # every vertex of ring ra within SAME_PLANE_M of the plane (nb, db)
        return bool(np.all(np.abs(V[ra] @ nb + db) <= SAME_PLANE_M))

    for i in range(len(faces)):
        for j in range(i + 1, len(faces)):
            (ri, ni, di, _), (rj, nj, dj, _) = faces[i], faces[j]
            if (float(ni @ nj) > 0.99 and on(ri, nj, dj) and on(rj, ni, di)
                    and _touching(ri, rj, V, TOUCH_M) is not None):
                parent[root(j)] = root(i)
    out = []
    for g in sorted({root(i) for i in range(len(faces))}):
        members = [faces[i] for i in range(len(faces)) if root(i) == g]
        ring = _join_rings([m[0] for m in members], V)
        n = members[0][1]
        out.append({"building_id": building_id, "normal": [float(x) for x in n], "d": members[0][2],
                    "polygon": [[float(x) for x in V[v]] for v in ring],
                    "area_m2": round(sum(m[3] for m in members), 4), "n_points": n_points})
    return out


def planes_json(result: BuildingsResult) -> dict:
    """The roof planes of the models in the ground truth's ``planes.json`` format."""
    planes = []
    for r in result.models:
        if r.solid.lod != "1.2":
            planes += roof_planes_of(r.solid, r.id, r.n_points)
            continue
        ring = np.asarray(r.footprint.exterior.coords)[:-1]
        planes.append({"building_id": r.id, "normal": [0.0, 0.0, 1.0], "d": -r.z_roof,
                       "polygon": [[float(x), float(y), r.z_roof] for x, y in ring],
                       "area_m2": round(float(r.footprint.area), 4), "n_points": r.n_points})
    return {"planes": planes}


def write_buildings(out_dir, result: BuildingsResult, *, source: str = "", config: BuildingsConfig | None = None,
                    ortho: np.ndarray | None = None, ortho_grid: RasterGrid | None = None, crs=None) -> dict:
    """``buildings.city.json``, ``buildings.obj``, ``buildings.stl``, ``footprints.geojson``,
    ``planes.json`` and ``report.json`` in ``out_dir`` (each written whole or not at all); with an
    orthophoto, ``crops/ID.tif`` — each building's crop (footprint + 1 m), georeferenced. ``crs`` (the
    cloud's) goes into each: CityJSON ``metadata.referenceSystem``, the GeoJSON ``crs`` member, the
    crops' GeoTIFF keys, and ``.prj`` sidecars for OBJ and STL."""
    out = pathlib.Path(out_dir)
    models = result.models
    meta = {"title": "gsrecon buildings", "source": source}
    if cityjson_reference(crs):
        meta["referenceSystem"] = cityjson_reference(crs)
    write_cityjson(out / "buildings.city.json", [r.solid for r in models], metadata=meta)
    meshes = [solid_to_trimesh(r.solid) for r in models]
    mesh = trimesh.util.concatenate(meshes) if meshes else trimesh.Trimesh()
    for ext in ("obj", "stl"):
        with atomic_path(out / f"buildings.{ext}") as tmp:
            mesh.export(str(tmp), file_type=ext)
        write_sidecar(out / f"buildings.{ext}", crs)
    features = [{"type": "Feature", "properties": r.to_json(),
                 "geometry": shapely.geometry.mapping(r.footprint) if r.footprint is not None else None}
                for r in result.records]
    geojson = {"type": "FeatureCollection", "features": features}
    code = crs.to_epsg(min_confidence=90) if crs is not None else None
    if code:   # the pre-RFC 7946 member that QGIS and GDAL read for a projected CRS
        geojson["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{code}"}}
    write_json(out / "footprints.geojson", geojson)
    write_json(out / "planes.json", planes_json(result))
    crops = 0
    if ortho is not None and ortho_grid is not None:
        for r in result.records:
            cropped = C.ortho_crop(ortho, ortho_grid, r.footprint) if r.footprint is not None else None
            if cropped is not None:
                write_geotiff(out / "crops" / f"{re.sub(r'[^A-Za-z0-9._-]', '_', r.id)}.tif", *cropped, crs=crs)
                crops += 1
    report = {"source": source, "crops": crops, "buildings": len(result.records), "models": len(models),
              "valid": sum(1 for r in models if not r.problems), "ground_share": result.ground_share,
              "removed": result.removed, "classes": result.classes,
              "min_plane_m2": result.min_plane_m2, "noise_m": round(result.noise_m, 4),
              "plane_distance_m": round(result.plane_distance_m, 4), "seconds": result.seconds,
              "records": [r.to_json() for r in result.records],
              "config": to_dict(config) if config else None}
    write_json(out / "report.json", report)
    return report
