"""Triangle meshes to polygonal solids: merge duplicate vertices, group coplanar triangles into faces."""

from __future__ import annotations

import numpy as np


def merge_vertices(verts: np.ndarray, tris: np.ndarray, tol: float = 1e-7):
    key = np.round(verts / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    new_tris = inverse[tris]
    keep = (new_tris[:, 0] != new_tris[:, 1]) & (new_tris[:, 1] != new_tris[:, 2]) & (new_tris[:, 0] != new_tris[:, 2])
    return verts[first], new_tris[keep]


def planar_faces(verts: np.ndarray, tris: np.ndarray, angle_tol: float = 1e-4, dist_tol: float = 1e-5):
    """Group edge-connected coplanar triangles into faces; return rings, tri->face, face planes.

    The planes' offsets are compared about the vertices' centre: in a national grid (coordinates of
    10^6 m) an offset n.x differs by centimetres between two triangles of one plane whose normals differ
    by 10^-8 in their last bits."""
    origin = verts.mean(axis=0) if len(verts) else np.zeros(3)
    verts_o = verts - origin
    e = np.cross(verts_o[tris[:, 1]] - verts_o[tris[:, 0]], verts_o[tris[:, 2]] - verts_o[tris[:, 0]])
    n = e / np.linalg.norm(e, axis=1, keepdims=True)
    d = -np.einsum("ij,ij->i", n, verts_o[tris[:, 0]])
    edge_owner: dict[tuple[int, int], int] = {}
    tl = tris.tolist()
    for t, (a, b, c) in enumerate(tl):
        edge_owner[(a, b)] = t
        edge_owner[(b, c)] = t
        edge_owner[(c, a)] = t
    nl, dl = n.tolist(), d.tolist()           # Python floats: the flood fill tests one pair at a time
    tri_face = [-1] * len(tl)
    planes, groups = [], []
    for seed in range(len(tl)):
        if tri_face[seed] >= 0:
            continue
        fid = len(planes)
        tri_face[seed] = fid
        stack = [seed]
        members = []
        ns, ds = nl[seed], dl[seed]
        while stack:
            t = stack.pop()
            members.append(t)
            a, b, c = tl[t]
            for u, v in ((a, b), (b, c), (c, a)):
                o = edge_owner.get((v, u))
                if o is not None and tri_face[o] < 0:
                    no = nl[o]
                    if no[0] * ns[0] + no[1] * ns[1] + no[2] * ns[2] > 1 - angle_tol \
                            and abs(dl[o] - ds) < dist_tol + 1e-4:
                        tri_face[o] = fid
                        stack.append(o)
        members.sort()
        groups.append(members)
        w = np.linalg.norm(e[members], axis=1)
        nn = (n[members] * w[:, None]).sum(axis=0)
        nn /= np.linalg.norm(nn)
        pts = verts_o[tris[members].reshape(-1)]
        planes.append((nn, float(-np.mean(pts @ nn)) - float(nn @ origin)))
    faces = []
    for fid, members in enumerate(groups):
        directed = []
        for t in members:
            a, b, c = tl[t]
            directed += [(a, b), (b, c), (c, a)]
        dset = set(directed)
        boundary = [(u, v) for (u, v) in directed if (v, u) not in dset]
        nxt: dict[int, list[int]] = {}
        for u, v in boundary:
            nxt.setdefault(u, []).append(v)
        rings = []
        while nxt:
            start = next(iter(nxt))
            ring = [start]
            cur = start
            while True:
                v = nxt[cur].pop()
                if not nxt[cur]:
                    del nxt[cur]
                if v == start:
                    break
                ring.append(v)
                cur = v
            rings.append(ring)
        if len(rings) > 1:          # outer ring first: the largest projected area
            nn = planes[fid][0]
            rings.sort(key=lambda r: -abs(ring_area(verts[r], nn)))
        faces.append(rings)
    return faces, np.asarray(tri_face, dtype=np.int64), planes


def ring_area(pts: np.ndarray, n: np.ndarray) -> float:
    q = np.roll(pts, -1, axis=0)
    return 0.5 * float(np.dot(np.cross(pts, q).sum(axis=0), n))
