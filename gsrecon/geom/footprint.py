"""Footprint regularisation and LoD1.2 prisms.

``regularize``: Douglas–Peucker simplification, the building's dominant orientation (length-weighted,
modulo 90°), every edge within ``angle_tol_deg`` of it or its perpendicular snapped to it, runs of
collinear snapped edges merged, vertices rebuilt as intersections of consecutive edge lines — right
angles restored. ``prism``: a closed, outward-oriented solid from the footprint between two heights,
with GroundSurface, WallSurface and RoofSurface faces.
"""

from __future__ import annotations

import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.cityjson import BuildingSolid, quantize_solid
from gsrecon.core.mesh import merge_vertices, planar_faces


def dominant_orientation(coords: np.ndarray) -> float:
    """Length-weighted dominant edge direction modulo 90 degrees, in radians in [0, pi/2)."""
    d = np.diff(coords, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    ang = np.arctan2(d[:, 1], d[:, 0])
    # angles modulo 90 deg: multiply by 4 and average on the circle
    c = np.sum(length * np.cos(4 * ang))
    s = np.sum(length * np.sin(4 * ang))
    return float((math.atan2(s, c) / 4) % (math.pi / 2))


def _intersect(p1, d1, p2, d2):
    m = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
    if abs(np.linalg.det(m)) < 1e-9:
        return None
    t = np.linalg.solve(m, np.asarray(p2) - np.asarray(p1))[0]
    return np.asarray(p1) + t * np.asarray(d1)


def regularize(poly, tolerance_m: float = 0.5, angle_tol_deg: float = 15.0, corner_cut_m: float = 5.0,
               theta: float | None = None):
    """A regular version of ``poly`` (shapely Polygon); falls back to the simplified polygon when the
    rebuilt ring is invalid or moves the area by more than 20 %. An unsnapped edge shorter than
    ``corner_cut_m`` between two perpendicular snapped edges is a cut corner (hulls cut re-entrant
    corners): it is dropped and the right angle restored. ``theta``: the orientation to snap to (default:
    the polygon's own dominant orientation; a roof part takes its building's)."""
    import shapely
    from shapely.geometry import Polygon

    if poly is None or poly.is_empty or poly.area <= 0:
        raise InputDataError("footprint has no area")
    simple = shapely.orient_polygons(poly.simplify(tolerance_m, preserve_topology=True))
    if simple.geom_type != "Polygon":
        return simple
    ring = np.asarray(simple.exterior.coords)
    if theta is None:
        theta = dominant_orientation(ring)
    tol = math.radians(angle_tol_deg)
    lines = []   # (point, direction, length, snapped)
    for a, b in zip(ring[:-1], ring[1:]):
        d = b - a
        length = float(np.hypot(*d))
        if length < 1e-9:
            continue
        ang = math.atan2(d[1], d[0])
        k = round((ang - theta) / (math.pi / 2))
        snapped = theta + k * math.pi / 2
        if abs(ang - snapped) < tol:
            lines.append([(a + b) / 2, np.array([math.cos(snapped), math.sin(snapped)]), length, k % 4])
        else:
            lines.append([(a + b) / 2, d / length, length, None])
    # snapped lines: offset from the hull's own vertices near them (outer quartile: a hull of points
    # lies inside the walls), not from the simplified edge, which cuts inward
    dense = np.asarray(shapely.orient_polygons(poly).exterior.coords)[:-1]
    for ln in lines:
        if ln[3] is None:
            continue
        p, d, L = ln[0], ln[1], ln[2]
        out_n = np.array([d[1], -d[0]])           # right of a counter-clockwise ring = outside
        rel = dense - p
        along, off = rel @ d, rel @ out_n
        near = (np.abs(along) <= L / 2) & (np.abs(off) <= 2 * tolerance_m)
        if near.sum() >= 3:
            ln[0] = p + out_n * float(np.percentile(off[near], 75))
    changed = True
    while changed and len(lines) > 3:
        changed = False
        for i, ln in enumerate(lines):
            a, b = lines[i - 1], lines[(i + 1) % len(lines)]
            if (ln[3] is None and ln[2] < corner_cut_m and a[3] is not None and b[3] is not None
                    and (a[3] - b[3]) % 2 == 1):
                lines.pop(i)
                changed = True
                break
    # merge consecutive collinear snapped lines (same direction, offsets within the tolerance)
    merged = []
    for ln in lines:
        if merged and ln[3] is not None and merged[-1][3] == ln[3]:
            p, d, L, k = merged[-1]
            normal = np.array([-d[1], d[0]])
            if abs(float(np.dot(ln[0] - p, normal))) < tolerance_m:
                w = L + ln[2]
                merged[-1] = [(p * L + ln[0] * ln[2]) / w, d, w, k]
                continue
        merged.append(ln)
    if len(merged) > 1 and merged[0][3] is not None and merged[0][3] == merged[-1][3]:
        p, d, L, k = merged[-1]
        normal = np.array([-d[1], d[0]])
        if abs(float(np.dot(merged[0][0] - p, normal))) < tolerance_m:
            w = L + merged[0][2]
            merged[0] = [(p * L + merged[0][0] * merged[0][2]) / w, d, w, k]
            merged.pop()
    if len(merged) < 3:
        return simple
    pts = []
    for i, (p, d, L, _) in enumerate(merged):
        q, e, L2 = merged[(i + 1) % len(merged)][:3]
        x = _intersect(p, d, q, e)
        if x is None:   # parallel neighbours with an offset: a perpendicular step where they meet
            j = ((p + d * L / 2) + (q - e * L2 / 2)) / 2
            pts.append(p + d * np.dot(j - p, d))
            pts.append(q + e * np.dot(j - q, e))
        else:
            pts.append(x)
    out = Polygon(pts)
    if not out.is_valid or abs(out.area - poly.area) > 0.2 * poly.area:
        return simple
    return shapely.orient_polygons(out)


def prism(bid: str, poly, z_base: float, z_top: float, attributes: dict | None = None,
          lod: str = "1.2") -> BuildingSolid:
    """An extruded footprint (no holes) as a closed solid with semantic surfaces."""
    import shapely

    if z_top <= z_base:
        raise InputDataError(f"{bid}: roof height {z_top:.2f} is not above the base {z_base:.2f}")
    poly = shapely.orient_polygons(poly)   # exterior counter-clockwise seen from above
    ring = np.asarray(poly.exterior.coords)[:-1]
    n = len(ring)
    if n < 3:
        raise InputDataError(f"{bid}: footprint has fewer than 3 corners")
    vertices = np.vstack([np.column_stack([ring, np.full(n, z_base)]), np.column_stack([ring, np.full(n, z_top)])])
    faces = [[list(range(n - 1, -1, -1))], [list(range(n, 2 * n))]]   # ground seen from below, roof from above
    semantics = ["GroundSurface", "RoofSurface"]
    for i in range(n):
        j = (i + 1) % n
        faces.append([[i, j, n + j, n + i]])
        semantics.append("WallSurface")
    return quantize_solid(BuildingSolid(id=bid, vertices=vertices, faces=faces, semantics=semantics,
                                        attributes=dict(attributes or {}), lod=lod))


def roof_manifold(poly, z_base: float, planes: list[tuple[np.ndarray, float]], z_cap: float):
    """The footprint prism (manifold3d) cut below every roof plane (n up, n.x + d = 0)."""
    import manifold3d
    import shapely

    ring = np.asarray(shapely.orient_polygons(poly).exterior.coords)[:-1]
    m = manifold3d.Manifold.extrude(manifold3d.CrossSection([ring]), z_cap - z_base).translate((0.0, 0.0, z_base))
    for n, d in planes:
        n = np.asarray(n, dtype=np.float64)
        m = m.trim_by_plane((-float(n[0]), -float(n[1]), -float(n[2])), float(d))
    return m


def solid_from_manifold(bid: str, m, attributes: dict | None = None, lod: str = "2.2") -> BuildingSolid:
    """A manifold3d solid as a BuildingSolid (see ``solid_from_mesh``)."""
    if m.is_empty():
        raise InputDataError(f"{bid}: the roof planes leave nothing of the footprint prism")
    mesh = m.to_mesh64()
    return solid_from_mesh(bid, np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3],
                           np.asarray(mesh.tri_verts, dtype=np.int64), attributes, lod)


def solid_from_mesh(bid: str, verts: np.ndarray, tris: np.ndarray, attributes: dict | None = None,
                    lod: str = "2.2") -> BuildingSolid:
    """A closed triangle mesh as a BuildingSolid: coplanar triangle groups become faces, typed by normal."""
    verts, tris = merge_vertices(verts, tris)
    faces, _, fplanes = planar_faces(verts, tris, angle_tol=1e-6, dist_tol=1e-4)
    semantics = ["GroundSurface" if n[2] < -0.99 else "RoofSurface" if n[2] > 0.05 else "WallSurface"
                 for n, _ in fplanes]
    return quantize_solid(BuildingSolid(id=bid, vertices=verts, faces=faces, semantics=semantics,
                                        attributes=dict(attributes or {}), lod=lod))


def roof_solid(bid: str, poly, z_base: float, planes: list[tuple[np.ndarray, float]], z_cap: float,
               attributes: dict | None = None) -> BuildingSolid:
    """LoD2.2 for a convex roof: the footprint prism cut below every roof plane, i.e. the roof is the
    lower envelope of the planes — exact for shed, gable, hip, pyramid, mansard and flat roofs over one
    convex part. Faces are the mesh's coplanar triangle groups. The slow reference (manifold3d CSG) for
    ``geom.roofmesh.partition_mesh``, which builds any footprint's roof directly."""
    return solid_from_manifold(bid, roof_manifold(poly, z_base, planes, z_cap), attributes)
