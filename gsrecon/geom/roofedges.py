"""The roof partition's first two steps (:mod:`gsrecon.geom.roofs`): which roof planes neighbour each other,
and along what — a common edge where two planes meet, a step where they do not.

- :func:`boundary_pairs`: planes whose points come within ``neighbour_m`` of each other, the midpoints of
  those close pairs tracing the boundary between them;
- :func:`shadow_pairs`: planes of one slope whose points are farther apart beside a step, the lower roof
  partly in the wall's shadow;
- :func:`edges_between`: each pair's boundary cut into pieces, each a common edge or a step (:func:`_step`);
- :func:`merge_close_edges`: near-duplicate lines made one.
"""

from __future__ import annotations

import math

import numpy as np

from gsrecon.core.cluster import pieces_within
from gsrecon.geom.roofs import Edge, PartitionConfig, _gradient, plane_z


def boundary_pairs(xy: np.ndarray, labels: np.ndarray, radius: float) -> dict:
    """(i, j) with i < j -> (midpoints [K, 2] of the close point pairs between planes i and j,
    indices of their points on plane i, indices of their points on plane j)."""
    from scipy.spatial import cKDTree

    lab = np.flatnonzero(labels >= 0)
    if len(lab) < 2:
        return {}
    tree = cKDTree(xy[lab])
    pairs = tree.query_pairs(radius, output_type="ndarray")
    a, b = lab[pairs[:, 0]], lab[pairs[:, 1]]
    diff = labels[a] != labels[b]
    a, b = a[diff], b[diff]
    swap = labels[a] > labels[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)        # a on the lower-numbered plane
    mids = (xy[a] + xy[b]) / 2
    out = {}
    key = labels[a] * (labels.max() + 1) + labels[b]
    for k in np.unique(key):
        m = key == k
        out[(int(labels[a[m][0]]), int(labels[b[m][0]]))] = (mids[m], np.unique(a[m]), np.unique(b[m]))
    return out


def shadow_pairs(xyz: np.ndarray, labels: np.ndarray, planes: list[tuple[np.ndarray, float]], radius: float,
                 shadow_tan: float, known: set, parallel_tan: float) -> dict:
    """:func:`boundary_pairs` of the plane pairs not in ``known`` across a step's shadow, for planes whose
    slopes differ by less than ``parallel_tan`` (a step's levels: where planes of other slopes are apart,
    the height between them grows with the distance from where they would meet, and says nothing of a
    wall; a mansard's steep faces come within a shadow's reach of each other round a corner): point pairs
    (a, b) on planes i and j with

        |xy_a - xy_b| <= radius + h shadow_tan,

    h the height between the two planes over the pair's midpoint (the wall a step there would have: the
    points' own height difference would also count a slope's rise, so that two patches of one steep face
    with a gap between them would pass), each point paired with its nearest on the other plane (both
    ways), and only where no point of a third plane lies within half their distance of their midpoint
    (planes with a narrow roof between them are that roof's neighbours, not each other's)."""
    from scipy.spatial import cKDTree

    ks = [k for k in np.unique(labels) if k >= 0]
    if len(ks) < 2 or shadow_tan <= 0:
        return {}
    own = {k: np.flatnonzero(labels == k) for k in ks}
    lo = {k: xyz[own[k]].min(axis=0) for k in ks}
    hi = {k: xyz[own[k]].max(axis=0) for k in ks}
    lab = np.flatnonzero(labels >= 0)
    trees: dict = {}                  # built on first use: most buildings have no pair to look at

    def tree(k):
        if k not in trees:
            trees[k] = cKDTree(xyz[own[k], :2] if k is not None else xyz[lab, :2])
        return trees[k]

    out = {}
    for i in ks:
        for j in ks:
            if j <= i or (int(i), int(j)) in known:
                continue
            gi, gj = _gradient(*planes[i]), _gradient(*planes[j])
            if math.hypot(gi[0] - gj[0], gi[1] - gj[1]) > parallel_tan:
                continue
            corners = np.array([[x, y] for x in (min(lo[i][0], lo[j][0]), max(hi[i][0], hi[j][0]))
                                for y in (min(lo[i][1], lo[j][1]), max(hi[i][1], hi[j][1]))])
            # the planes' height apart is linear in xy: at most its largest over the pair's box's corners
            reach = radius + float(np.abs(plane_z(*planes[i], corners) - plane_z(*planes[j], corners)).max()) * shadow_tan
            if np.any(lo[i][:2] - reach > hi[j][:2]) or np.any(lo[j][:2] - reach > hi[i][:2]):
                continue                   # farther apart than any shadow
            found = []
            for p, q in ((i, j), (j, i)):
                d, nn = tree(q).query(xyz[own[p], :2], k=1, distance_upper_bound=reach)
                hit = np.isfinite(d)
                a, b = own[p][hit], own[q][nn[hit]]
                mid = (xyz[a, :2] + xyz[b, :2]) / 2
                wall = np.abs(plane_z(*planes[p], mid) - plane_z(*planes[q], mid))
                ok = d[hit] <= radius + wall * shadow_tan
                found.append((a[ok], b[ok]) if p == i else (b[ok], a[ok]))
            a = np.concatenate([found[0][0], found[1][0]])
            b = np.concatenate([found[0][1], found[1][1]])
            if not len(a):
                continue
            mids = (xyz[a, :2] + xyz[b, :2]) / 2
            half = np.linalg.norm(xyz[a, :2] - xyz[b, :2], axis=1) / 2
            clear = np.array([all(labels[lab[t]] in (i, j) for t in ts)
                              for ts in tree(None).query_ball_point(mids, half * (1 - 1e-9))], dtype=bool)
            if clear.any():
                out[(int(i), int(j))] = (mids[clear], np.unique(a[clear]), np.unique(b[clear]))
    return out


def edges_between(planes: list[tuple[np.ndarray, float]], xyz: np.ndarray, labels: np.ndarray,
                  theta: float, cfg: PartitionConfig, spacing_m: float) -> list[Edge]:
    """The common edges and steps of every pair of neighbouring planes. Two planes may border each
    other in several places (a main roof split by a higher wing borders it on both sides), so their
    boundary is cut into connected pieces first, each judged on its own: on the planes' intersection
    line it is a common edge, else a step. A step stands on the edge of the *upper* plane's points (a
    lidar or camera sees a wall's top edge, while the lower roof beside it lies partly in the wall's
    shadow), half a point spacing beyond them."""
    from scipy.spatial import cKDTree

    xy = xyz[:, :2]
    edges = []
    tan_par = math.tan(math.radians(cfg.parallel_deg))
    pairs = {k: v for k, v in boundary_pairs(xy, labels, cfg.neighbour_m).items()
             if len(v[0]) >= cfg.min_boundary_pairs}
    shadowed = shadow_pairs(xyz, labels, planes, cfg.neighbour_m, math.tan(math.radians(cfg.shadow_deg)), set(pairs),
                            tan_par)
    pairs.update(shadowed)
    for (i, j), (mids, on_i, on_j) in sorted(pairs.items()):
        if len(mids) < cfg.min_boundary_pairs:
            continue
        near_m = cfg.neighbour_m       # a piece's points: those this close to its midpoints
        if (i, j) in shadowed:         # ... or as far as the farthest pair's across the shadow
            near_m += float(max(cKDTree(xy[on]).query(mids, k=1)[0].max() for on in (on_i, on_j)))
        gi, gj = _gradient(*planes[i]), _gradient(*planes[j])
        g = np.array([gi[0] - gj[0], gi[1] - gj[1]])
        c = gi[2] - gj[2]
        gn = float(np.hypot(*g))
        pieces = pieces_within(mids, cfg.neighbour_m)
        met = False
        for piece in np.unique(pieces):
            m = mids[pieces == piece]
            if len(m) < cfg.min_boundary_pairs:
                continue
            if gn > tan_par and float(np.median(np.abs(m @ g + c) / gn)) <= cfg.edge_offset_m:
                if not met:       # one intersection line, however many pieces lie on it
                    direction = np.array([-g[1], g[0]]) / gn
                    p0 = -c * g / gn ** 2
                    p0 = p0 + direction * float((m.mean(axis=0) - p0) @ direction)
                    edges.append(Edge(i, j, "meet", p0, direction, len(m)))
                    met = True
                continue
            edges.append(_step(i, j, m, xyz, on_i, on_j, theta, cfg, spacing_m, near_m, level=gn <= tan_par))
    return edges


def _step(i, j, mids, xyz, on_i, on_j, theta, cfg, spacing_m, near_m, level: bool = False) -> Edge:
    """A step along one boundary piece: the line of its midpoints (snapped to the dominant orientation
    when close), moved onto the upper plane's edge. Between two planes of one slope (``level``), a piece
    spanning less than twice ``neighbour_m`` (a few pairs where most of the lower roof lies in the wall's
    shadow) has no direction of its own: its wall runs along the footprint's axis more nearly across the
    way from the upper plane's points to the lower's. Other planes judged to step (a mansard's steep faces
    under noise) keep their pieces' own direction."""
    from scipy.spatial import cKDTree

    xy = xyz[:, :2]
    centre = mids.mean(axis=0)
    axes = [np.array([math.cos(theta + k * math.pi / 2), math.sin(theta + k * math.pi / 2)]) for k in (0, 1)]
    short = level
    if len(mids) >= 2:
        _, sv, vt = np.linalg.svd(mids - centre, full_matrices=False)
        direction = vt[0]
        # the span of uniformly spread midpoints: sqrt(12) x their standard deviation along the line
        short = level and math.sqrt(12.0) * float(sv[0]) / math.sqrt(len(mids)) < 2 * cfg.neighbour_m
    else:
        direction = axes[0]
    ang = math.atan2(direction[1], direction[0])
    k = round((ang - theta) / (math.pi / 2))
    if abs(ang - (theta + k * math.pi / 2)) < math.radians(cfg.snap_deg):
        a = theta + k * math.pi / 2
        direction = np.array([math.cos(a), math.sin(a)])
    direction = direction / np.linalg.norm(direction)
    # this piece's points on either side
    tree = cKDTree(mids)
    near_i = on_i[np.isfinite(tree.query(xy[on_i], k=1, distance_upper_bound=near_m)[0])]
    near_j = on_j[np.isfinite(tree.query(xy[on_j], k=1, distance_upper_bound=near_m)[0])]
    if not len(near_i) or not len(near_j):
        return Edge(i, j, "step", centre, direction, len(mids))
    upper, lower = (near_i, near_j) if np.median(xyz[near_i, 2]) > np.median(xyz[near_j, 2]) else (near_j, near_i)
    if short:
        across = xy[lower].mean(axis=0) - xy[upper].mean(axis=0)
        direction = min(axes, key=lambda d: abs(float(d @ across)))
    nrm = np.array([-direction[1], direction[0]])
    if float((xy[lower].mean(axis=0) - xy[upper].mean(axis=0)) @ nrm) < 0:
        nrm = -nrm                                     # pointing from the upper plane to the lower
    off = (xy[upper] - centre) @ nrm
    centre = centre + nrm * (float(np.percentile(off, 90)) + spacing_m / 2)
    return Edge(i, j, "step", centre, direction, len(mids))


def merge_close_edges(edges: list[Edge], footprint, angle_deg: float, offset_m: float,
                      planes: list[tuple[np.ndarray, float]] | None = None) -> list[Edge]:
    """Edges whose lines run within ``angle_deg`` and ``offset_m`` of each other across the footprint
    are one line (the one traced by more boundary pairs): near-duplicates would only cut slivers.

    Two common edges ("meet": exact intersection lines) are one line only when they are the
    intersection of the same two planes, up to ``angle_deg`` between their normals (``planes`` given):
    a plane found twice gives its ridge twice. Where a wing's ridge ends just below a main ridge, the
    valley of one wing face with the main roof's near face and the valley of the other wing face with
    the far face run parallel, a few decimetres apart (0.29 m on the gable T of ``tests/test_roofs.py``);
    taken for one line they lose the strips of the main roof's faces between them."""
    c = np.array(footprint.centroid.coords[0])
    ring = np.asarray(footprint.exterior.coords)
    reach = float(np.max(np.linalg.norm(ring - c, axis=1)))
    cos_lim = math.cos(math.radians(angle_deg))

    def same_plane(a: int, b: int) -> bool:
        return a == b or float(planes[a][0] @ planes[b][0]) >= cos_lim

    def same_pair(e: Edge, k: Edge) -> bool:
        if planes is None or e.kind != "meet" or k.kind != "meet":
            return True
        return (same_plane(e.i, k.i) and same_plane(e.j, k.j)) or (same_plane(e.i, k.j) and same_plane(e.j, k.i))

    kept: list[Edge] = []
    for e in sorted(edges, key=lambda e: -e.pairs):
        dup = False
        for k in kept:
            if abs(float(e.direction @ k.direction)) < cos_lim or not same_pair(e, k):
                continue
            nrm = np.array([-k.direction[1], k.direction[0]])
            # offsets of e's line from k's at the two ends of the footprint's reach
            foot = e.point + e.direction * float((c - e.point) @ e.direction)
            ends = [foot + t * e.direction for t in (-reach, reach)]
            if max(abs(float((p - k.point) @ nrm)) for p in ends) <= offset_m:
                dup = True
                break
        if not dup:
            kept.append(e)
    return kept
