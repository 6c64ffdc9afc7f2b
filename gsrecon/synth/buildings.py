"""Building geometry of the synthetic town: exact solids with planar roof faces.

A building is a union of convex parts. Each part is a rectangle (in its own frame)
extruded from a base height up to a roof that is the *lower envelope* (minimum) of a
few planes — that single rule gives flat, gable, hip, shed, pyramid and mansard roofs,
chimneys and dormers. Convex parts are unioned with manifold3d, which returns a closed,
oriented manifold; coplanar triangles are then merged into the polygonal faces of a
CityJSON solid, and every roof face is matched to the analytic plane it came from.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.io.cityjson import BuildingSolid
from gsrecon.core.mesh import merge_vertices, planar_faces


@dataclasses.dataclass
class Plane:
    """z = c0 + gx * x + gy * y in world coordinates; ``part`` names where it comes from."""

    gx: float
    gy: float
    c0: float
    part: str = "roof"

    def z(self, xy: np.ndarray) -> np.ndarray:
        return self.c0 + self.gx * xy[..., 0] + self.gy * xy[..., 1]

    def unit(self) -> tuple[np.ndarray, float]:
        """Unit upward normal n and offset d with n . p + d = 0."""
        n = np.array([-self.gx, -self.gy, 1.0])
        s = np.linalg.norm(n)
        return n / s, -self.c0 / s


@dataclasses.dataclass
class Part:
    """A convex solid: rectangle ``corners`` [4, 2] (world xy, CCW), ``base_z``, roof ``planes``."""

    corners: np.ndarray
    base_z: float
    planes: list[Plane]
    kind: str = "wing"  # wing | chimney | dormer

    def roof_z(self, xy: np.ndarray) -> np.ndarray:
        return np.min(np.stack([p.z(xy) for p in self.planes]), axis=0)

    def vertices(self) -> np.ndarray:
        """All vertices of the convex solid: base corners and the roof's vertices."""
        tops = [self.corners]
        for i, p in enumerate(self.planes):
            poly = self.corners
            for j, q in enumerate(self.planes):
                if i != j:
                    # keep where p <= q:  (p - q)(x) <= 0
                    poly = _clip(poly, p.gx - q.gx, p.gy - q.gy, p.c0 - q.c0)
                    if len(poly) == 0:
                        break
            if len(poly):
                tops.append(poly)
        top_xy = np.concatenate(tops)
        top = np.column_stack([top_xy, self.roof_z(top_xy)])
        base = np.column_stack([self.corners, np.full(4, self.base_z)])
        return np.concatenate([base, top])


def _clip(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex ``poly`` [K, 2] where a*x + b*y + c <= 0."""
    if len(poly) == 0:
        return poly
    val = a * poly[:, 0] + b * poly[:, 1] + c
    tol = 1e-12
    out = []
    k = len(poly)
    for i in range(k):
        j = (i + 1) % k
        pi, pj, vi, vj = poly[i], poly[j], val[i], val[j]
        if vi <= tol:
            out.append(pi)
        if (vi < -tol and vj > tol) or (vi > tol and vj < -tol):
            t = vi / (vi - vj)
            out.append(pi + t * (pj - pi))
    return np.asarray(out).reshape(-1, 2)


class Frame:
    """A 2D rigid frame: local (u, v) -> world xy = origin + R(theta) @ (u, v)."""

    def __init__(self, origin, theta: float):
        self.origin = np.asarray(origin, dtype=np.float64)
        c, s = math.cos(theta), math.sin(theta)
        self.R = np.array([[c, -s], [s, c]])

    def to_world(self, uv) -> np.ndarray:
        return np.asarray(uv, dtype=np.float64) @ self.R.T + self.origin

    def plane(self, gu: float, gv: float, c: float, part: str = "roof") -> Plane:
        """World plane of local z = c + gu * u + gv * v."""
        g = self.R @ np.array([gu, gv])
        return Plane(float(g[0]), float(g[1]), float(c - g @ self.origin), part)

    def sub(self, uv, theta: float) -> "Frame":
        f = Frame(self.to_world(uv), 0.0)
        f.R = self.R @ np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        return f


def rect_corners(frame: Frame, a: float, b: float) -> np.ndarray:
    """World corners (CCW) of the local rectangle [-a, a] x [-b, b]."""
    return frame.to_world([[-a, -b], [a, -b], [a, b], [-a, b]])


def roof_planes(kind: str, frame: Frame, a: float, b: float, eave: float, rng: np.random.Generator,
                pitch_deg: float) -> list[Plane]:
    """Planes of a ``kind`` roof on the local rectangle [-a, a] x [-b, b]; the ridge runs along u."""
    s = math.tan(math.radians(pitch_deg))
    P = frame.plane
    if kind in ("flat", "stepped"):
        return [P(0, 0, eave)]
    if kind == "shed":
        return [P(0, s, eave + s * b)]
    if kind == "gable":
        return [P(0, -s, eave + s * b), P(0, s, eave + s * b)]
    if kind == "hip":
        return [P(0, -s, eave + s * b), P(0, s, eave + s * b), P(-s, 0, eave + s * a), P(s, 0, eave + s * a)]
    if kind == "pyramid":
        rise = s * min(a, b)
        su, sv = rise / a, rise / b
        return [P(0, -sv, eave + sv * b), P(0, sv, eave + sv * b), P(-su, 0, eave + su * a), P(su, 0, eave + su * a)]
    if kind == "mansard":
        steep = math.tan(math.radians(70.0))
        lower = 2.2
        inset = lower / steep
        s2 = math.tan(math.radians(18.0))
        brk = eave + lower
        return [P(0, -steep, eave + steep * b), P(0, steep, eave + steep * b),
                P(-steep, 0, eave + steep * a), P(steep, 0, eave + steep * a),
                P(0, -s2, brk + s2 * (b - inset)), P(0, s2, brk + s2 * (b - inset)),
                P(-s2, 0, brk + s2 * (a - inset)), P(s2, 0, brk + s2 * (a - inset))]
    raise ValueError(f"unknown roof type {kind!r}")


@dataclasses.dataclass
class BuildingSpec:
    """What the generator decided for one building (also written to the scene description)."""

    id: str
    footprint: str
    roof_type: str
    parts: list[Part]
    eave_m: float
    base_z: float
    facade_rgb: tuple
    roof_material: str  # tiles | flat | green
    roof_rgb: tuple

    @property
    def wings(self) -> list[Part]:
        return [p for p in self.parts if p.kind == "wing"]


def make_building(bid: str, lot_center, lot_half: float, roof_type: str, footprint: str,
                  terrain_z, rng: np.random.Generator, *, chimney_p: float, dormer_p: float,
                  green_p: float) -> BuildingSpec:
    """A building of ``footprint`` and ``roof_type`` centred in a square lot of half-size ``lot_half``.

    ``terrain_z(xy [N, 2]) -> z [N]`` places the base at the lowest terrain under the footprint.
    """
    W = rng.uniform(11.0, 17.0)
    D = rng.uniform(7.0, 9.5)
    D2 = rng.uniform(5.5, D)
    L2 = rng.uniform(4.0, 7.5)
    if roof_type == "pyramid":
        W = D = rng.uniform(8.0, 11.0)
    # wings in building-local coordinates: (centre u, centre v, half-size a along ridge, half-size b, angle)
    wings = [(0.0, 0.0, W / 2, D / 2, 0.0)]
    side_v = (D / 2 + L2 - D / 2) / 2  # side wing spans v in [-D/2, D/2 + L2]
    side_b = (D + L2) / 2
    if footprint == "L":
        wings.append((W / 2 - D2 / 2, side_v, side_b, D2 / 2, math.pi / 2))
    elif footprint == "T":
        wings.append((0.0, side_v, side_b, D2 / 2, math.pi / 2))
    elif footprint == "U":
        wings.append((W / 2 - D2 / 2, side_v, side_b, D2 / 2, math.pi / 2))
        wings.append((-W / 2 + D2 / 2, side_v, side_b, D2 / 2, math.pi / 2))
    elif roof_type == "stepped":  # a rectangle with two levels
        wings = [(-W / 4, 0.0, W / 4 + 0.5, D / 2, 0.0), (W / 4, 0.0, W / 4 + 0.5, D / 2, 0.0)]  # overlap: no touching faces
    # fit the rotated building into the lot
    theta = rng.uniform(-0.45, 0.45)
    pts = []
    for (cu, cv, a, b, ang) in wings:
        f = Frame((cu, cv), ang)
        pts.append(rect_corners(f, a, b))
    pts = np.concatenate(pts)
    mid = (pts.min(axis=0) + pts.max(axis=0)) / 2
    c, s = math.cos(theta), math.sin(theta)
    rot = (pts - mid) @ np.array([[c, -s], [s, c]]).T
    half = np.abs(rot).max()
    scale = min(1.0, lot_half / half)
    frame = Frame(np.asarray(lot_center, dtype=np.float64), theta)

    def wing_frame(cu, cv, ang):
        return frame.sub(((np.array([cu, cv]) - mid) * scale), ang)

    corners_all = np.concatenate([rect_corners(wing_frame(cu, cv, ang), a * scale, b * scale)
                                  for (cu, cv, a, b, ang) in wings])
    base_z = float(terrain_z(corners_all).min()) - 0.1
    storeys = int(rng.integers(2, 4))
    eave = base_z + 0.3 + 3.0 * storeys
    pitch = float(rng.uniform(28.0, 42.0)) if roof_type != "shed" else float(rng.uniform(10.0, 18.0))
    parts: list[Part] = []
    for k, (cu, cv, a, b, ang) in enumerate(wings):
        f = wing_frame(cu, cv, ang)
        a, b = a * scale, b * scale
        wing_eave = eave + (3.0 * k if roof_type == "stepped" else 0.0)
        parts.append(Part(rect_corners(f, a, b), base_z, roof_planes(roof_type, f, a, b, wing_eave, rng, pitch)))
    main = parts[0]
    fmain = wing_frame(*wings[0][:2], wings[0][4])
    a_m, b_m = wings[0][2] * scale, wings[0][3] * scale
    sloped = roof_type in ("gable", "hip", "mansard", "pyramid")
    if sloped and rng.random() < chimney_p:
        cu = rng.uniform(-0.5, 0.5) * a_m
        cv = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.5) * b_m
        cf = fmain.sub((cu, cv), 0.0)
        cc = rect_corners(cf, 0.35, 0.35)
        top = float(main.roof_z(cc).max()) + 1.0
        parts.append(Part(cc, eave - 1.0, [Plane(0.0, 0.0, top, "chimney")], "chimney"))
    if roof_type == "gable" and b_m >= 3.4 and rng.random() < dormer_p:
        s = math.hypot(main.planes[1].gx, main.planes[1].gy)
        w = 1.1  # dormer half-width
        v_front = b_m - 0.8
        z_de = eave + 0.8 * s + 1.3
        sd = math.tan(math.radians(35.0))
        ridge = z_de + sd * w
        if ridge < eave + s * b_m - 0.3:
            v_back = b_m - (ridge - eave) / s - 0.3
            cu = rng.uniform(-0.4, 0.4) * a_m
            depth = (v_front - v_back) / 2
            df = fmain.sub((cu, (v_front + v_back) / 2), math.pi / 2)  # dormer ridge across the main ridge
            dc = rect_corners(df, depth, w)
            parts.append(Part(dc, eave - 0.5, [df.plane(0, -sd, z_de + sd * w, "dormer"),
                                               df.plane(0, sd, z_de + sd * w, "dormer")], "dormer"))
    flatlike = roof_type in ("flat", "shed", "stepped")
    if flatlike and rng.random() < green_p:
        roof_material, roof_rgb = "green", (0.27, 0.44, 0.17)
    elif flatlike:
        g = rng.uniform(0.42, 0.6)
        roof_material, roof_rgb = "flat", (g, g, g * 0.97)
    else:
        palette = [(0.55, 0.22, 0.15), (0.42, 0.25, 0.18), (0.3, 0.3, 0.33), (0.6, 0.35, 0.2)]
        roof_material, roof_rgb = "tiles", palette[int(rng.integers(len(palette)))]
    facades = [(0.85, 0.8, 0.7), (0.78, 0.75, 0.72), (0.9, 0.86, 0.78), (0.75, 0.62, 0.5), (0.7, 0.72, 0.75)]
    facade = facades[int(rng.integers(len(facades)))]
    return BuildingSpec(bid, footprint, roof_type, parts, float(eave - base_z), base_z, facade,
                        roof_material, roof_rgb)


@dataclasses.dataclass
class BuildingModel:
    """The unioned solid of a building and its faces."""

    spec: BuildingSpec
    vertices: np.ndarray          # [V, 3]
    triangles: np.ndarray         # [T, 3] outward CCW
    tri_face: np.ndarray          # [T] face index of each triangle
    faces: list[list[list[int]]]  # polygon rings per face
    face_semantic: list[str]      # RoofSurface | WallSurface | GroundSurface
    face_plane: list[tuple[np.ndarray, float]]  # unit normal, d
    face_part: list[str]          # roof | chimney | dormer | wall | ground
    face_area: np.ndarray         # [F] m^2

    def solid(self, attributes: dict) -> BuildingSolid:
        return BuildingSolid(self.spec.id, self.vertices, self.faces, self.face_semantic, attributes, "2.2")


def union_solid(spec: BuildingSpec) -> BuildingModel:
    """Union the parts of ``spec`` (manifold3d) and split the result into planar faces."""
    import manifold3d

    solids = [manifold3d.Manifold.hull_points(p.vertices()) for p in spec.parts]
    m = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add) if len(solids) > 1 else solids[0]
    mesh = m.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    tris = np.asarray(mesh.tri_verts, dtype=np.int64)
    verts, tris = merge_vertices(verts, tris)
    faces, tri_face, planes = planar_faces(verts, tris)
    design = [(pl.unit(), pl.part) for part in spec.parts for pl in part.planes]
    semantic, part_of, areas = [], [], []
    tri_area = 0.5 * np.linalg.norm(np.cross(verts[tris[:, 1]] - verts[tris[:, 0]],
                                             verts[tris[:, 2]] - verts[tris[:, 0]]), axis=1)
    for fi, (n, d) in enumerate(planes):
        if n[2] < -0.99:
            semantic.append("GroundSurface"), part_of.append("ground")
        elif n[2] > 0.05:
            semantic.append("RoofSurface")
            best = min(design, key=lambda pd: np.linalg.norm(pd[0][0] - n) + abs(pd[0][1] - d))
            part_of.append(best[1])
            if np.linalg.norm(best[0][0] - n) < 1e-4 and abs(best[0][1] - d) < 1e-3:
                planes[fi] = best[0]  # the analytic plane, exact
        else:
            semantic.append("WallSurface"), part_of.append("wall")
        areas.append(float(tri_area[tri_face == fi].sum()))
    return BuildingModel(spec, verts, tris, tri_face, faces, semantic, planes, part_of, np.asarray(areas))
