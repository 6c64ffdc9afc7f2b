"""The solid over a roof partition as a 2.5D triangle mesh (:func:`partition_mesh`): each cell's roof on its
plane, a ground face, walls on the outline and wherever neighbouring cells' roofs differ."""

from __future__ import annotations

import numpy as np
import shapely
from scipy.spatial import cKDTree

from gsrecon.core.errors import InputDataError
from gsrecon.geom.roofs import RoofPartition, plane_height

_MERGE_M = 1e-3   # arrangement nodes closer than this are one mesh vertex


class LowRoofPlane(InputDataError):
    """A roof plane that comes within ``min_height_m`` of the base over one of its cells (``plane``: its
    index in the planes the mesh was made of)."""

    def __init__(self, plane: int, min_height_m: float):
        self.plane = plane
        super().__init__(f"roof plane {plane} comes within {min_height_m} m of the base")


def partition_mesh(part: RoofPartition, planes: list[tuple[np.ndarray, float]], z_base: float,
                   min_height_m: float = 0.5, by_cells: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The closed, outward-oriented triangle mesh (vertices [V, 3], triangles [T, 3]) of the solid whose
    roof over each cell is the cell's plane, walls standing where neighbouring cells' roofs differ.

    Built directly as a 2.5D mesh (no CSG): the pieces tile the footprint with shared vertices, so each
    top face, each bottom face and each wall meet their neighbours exactly. Where two neighbouring roofs
    cross along an edge, the crossing point is inserted into both pieces first, so no wall has a vertex
    its neighbouring faces lack. The pieces are the partition's regions (its cells of one plane merged,
    each connected part on its own: no wall stands between cells of one plane, and a region's outline
    keeps every node of the cells around it); ``by_cells``: the cells themselves, the reference (a
    roof of 23 planes over 1,215 cells: 1,215 triangulations instead of a few dozen)."""

    tol = 1e-7
    if by_cells:
        cells, lab = list(part.cells), np.asarray(part.cell_plane)
    else:
        pieces = [(g, k) for poly, k in part.regions for g in shapely.get_parts(poly) if g.area > 0]
        cells, lab = [g for g, _ in pieces], np.array([k for _, k in pieces], dtype=np.int64)
    # arrangement nodes closer than _MERGE_M are one vertex (lines crossing almost at one point, as at a
    # pyramid's apex, leave nodes a fraction of a millimetre apart, and an edge no mesh can close)
    corners = np.unique(np.concatenate([np.asarray(r.coords)[:-1] for c in cells
                                        for r in [c.exterior, *c.interiors]]), axis=0)
    parent = np.arange(len(corners))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in cKDTree(corners).query_pairs(_MERGE_M):
        ra, rb = root(a), root(b)
        parent[max(ra, rb)] = min(ra, rb)
    rep = {(float(p[0]), float(p[1])): corners[root(i)] for i, p in enumerate(corners)}
    key2 = {}
    xy = []

    def vid(p) -> int:
        p = rep.get((float(p[0]), float(p[1])), p)
        k = (round(p[0] / tol), round(p[1] / tol))
        if k not in key2:
            key2[k] = len(xy)
            xy.append((float(p[0]), float(p[1])))
        return key2[k]

    rings = []       # per cell: list of rings (vertex ids), exterior CCW, holes CW
    for cell in cells:
        cell = shapely.orient_polygons(cell)
        rs = [[vid(p) for p in np.asarray(cell.exterior.coords)[:-1]]]
        rs += [[vid(p) for p in np.asarray(r.coords)[:-1]] for r in cell.interiors]
        rs = [_dedupe(r) for r in rs]
        # a cell that merging collapsed (all within _MERGE_M) is no cell
        rings.append([r for r in rs if len(r) >= 3] if len(rs[0]) >= 3 else [])
    owner = {}
    for c, rs in enumerate(rings):
        for r in rs:
            for a, b in zip(r, r[1:] + r[:1]):
                owner[(a, b)] = c

    def h(c, v):
        n, d = planes[lab[c]]
        return plane_height(n, d, *xy[v])

    # roofs that cross along a shared edge: insert the crossing point into both cells' rings
    split = {}
    for (a, b), c in owner.items():
        o = owner.get((b, a))
        if o is None or a > b or lab[o] == lab[c]:
            continue
        da, db = h(c, a) - h(o, a), h(c, b) - h(o, b)
        if (da > tol and db < -tol) or (da < -tol and db > tol):
            t = da / (da - db)
            pa, pb = np.asarray(xy[a]), np.asarray(xy[b])
            m = vid(pa + t * (pb - pa))
            split[(a, b)], split[(b, a)] = m, m
    if split:
        for c, rs in enumerate(rings):
            for ri, r in enumerate(rs):
                out = []
                for a, b in zip(r, r[1:] + r[:1]):
                    out.append(a)
                    if (a, b) in split:
                        out.append(split[(a, b)])
                rs[ri] = out
        owner = {}
        for c, rs in enumerate(rings):
            for r in rs:
                for a, b in zip(r, r[1:] + r[:1]):
                    owner[(a, b)] = c
    xy_arr = np.asarray(xy)
    key3 = {}
    verts = []

    def v3(v, z) -> int:
        k = (v, round(z / 1e-6))
        if k not in key3:
            key3[k] = len(verts)
            verts.append((xy_arr[v, 0], xy_arr[v, 1], z))
        return key3[k]

    # every height a vertex carries (the base and the roof of each cell around it): a wall's vertical
    # side must hold all of them that lie along it, or the mesh would have T-junctions there
    heights: dict[int, set] = {}
    for c, rs in enumerate(rings):
        for v in (v for r in rs for v in r):
            heights.setdefault(v, {z_base}).add(h(c, v))
    tris = []
    for c, rs in enumerate(rings):
        if not rs:
            continue
        ids = [v for r in rs for v in r]
        top = {v: h(c, v) for v in ids}
        if min(top.values()) < z_base + min_height_m:
            raise LowRoofPlane(int(lab[c]), min_height_m)
        for t in _triangulate(xy_arr, rs):
            a, b, cc = t
            tris.append((v3(a, top[a]), v3(b, top[b]), v3(cc, top[cc])))       # roof: CCW from above
            tris.append((v3(cc, z_base), v3(b, z_base), v3(a, z_base)))         # ground: CW from above
        for r in rs:
            for a, b in zip(r, r[1:] + r[:1]):
                o = owner.get((b, a))
                ha, hb = top[a], top[b]
                la, lb = (z_base, z_base) if o is None else (h(o, a), h(o, b))
                # this cell's wall where it stands higher than its right-hand neighbour (or the outside)
                if ha <= la + tol and hb <= lb + tol:
                    continue
                tris.extend(_wall(a, b, la, lb, ha, hb, heights, xy_arr, v3))
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64)


def _wall(a, b, la, lb, ha, hb, heights, xy, v3) -> list[tuple[int, int, int]]:
    """Triangles of the vertical wall on edge a->b between the lower roof (la, lb) and the upper one
    (ha, hb), facing right of a->b, with every height the two vertices carry along its sides.

    The wall is a strip between two vertical sides (over a and over b), so the two sides' height
    chains are zipped bottom to top — each triangle takes the next height of one side — which needs no
    general polygon triangulation (constrained Delaunay failed on walls tapering to a sliver)."""
    eps = 1e-9
    ha, hb = max(ha, la), max(hb, lb)
    left = [la] + [z for z in sorted(heights[a]) if la + eps < z < ha - eps] + ([ha] if ha > la + eps else [])
    right = [lb] + [z for z in sorted(heights[b]) if lb + eps < z < hb - eps] + ([hb] if hb > lb + eps else [])
    if len(left) + len(right) < 3:
        return []
    out = []
    i = j = 0
    # in the wall's own (s, z) plane (s along a->b), seen from outside: (a, z) then (b, z) then up is
    # counter-clockwise, the orientation the roof and ground faces use
    while i < len(left) - 1 or j < len(right) - 1:
        if j == len(right) - 1 or (i < len(left) - 1 and left[i + 1] <= right[j + 1]):
            out.append((v3(a, left[i]), v3(b, right[j]), v3(a, left[i + 1])))
            i += 1
        else:
            out.append((v3(a, left[i]), v3(b, right[j]), v3(b, right[j + 1])))
            j += 1
    return out


def _dedupe(ring: list[int]) -> list[int]:
    out = [v for i, v in enumerate(ring) if v != ring[i - 1]]
    return out


def _triangulate(xy: np.ndarray, rings: list[list[int]]) -> list[tuple[int, int, int]]:
    """Constrained Delaunay triangles of a polygon given by vertex-id rings, CCW, as vertex ids."""

    poly = shapely.Polygon(xy[rings[0]], [xy[r] for r in rings[1:]])
    lookup = {(float(xy[v, 0]), float(xy[v, 1])): v for r in rings for v in r}
    out = []
    try:
        tris = shapely.constrained_delaunay_triangles(poly)
    except shapely.errors.GEOSException as e:
        raise InputDataError(f"a roof cell cannot be triangulated ({e})") from None
    for t in shapely.get_parts(tris):
        c = np.asarray(t.exterior.coords)[:3]
        ids = [lookup[(float(p[0]), float(p[1]))] for p in c]
        area2 = ((c[1, 0] - c[0, 0]) * (c[2, 1] - c[0, 1]) - (c[2, 0] - c[0, 0]) * (c[1, 1] - c[0, 1]))
        if abs(area2) < 1e-12:
            continue
        out.append(tuple(ids) if area2 > 0 else (ids[0], ids[2], ids[1]))
    return out
