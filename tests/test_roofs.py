"""LoD2.2 over any footprint: the roof planes' partition (geom.roofs) against exact synthetic roofs and
against the lower-envelope reference on convex footprints."""

import math
import types

import numpy as np
import pytest
import shapely

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.cityjson import check_solid, solid_to_trimesh
from gsrecon.eval.buildings import plane_matches
from gsrecon.geom.footprint import roof_solid, solid_from_mesh
from gsrecon.geom.buildings import BuildingsConfig, thin_xy
from gsrecon.geom.buildings_io import roof_planes_of
from gsrecon.geom.chimneys import ChimneyConfig
from gsrecon.geom.lod22 import Lod22Config, lod22_solid
from gsrecon.geom.roofmesh import partition_mesh
from gsrecon.geom.roofpartition import fix_pinches, partition_roof
from gsrecon.geom.roofedges import merge_close_edges, shadow_pairs
from gsrecon.geom.roofs import Edge, PartitionConfig, RoofPartition, plane_z
from gsrecon.synth.buildings import make_building, union_solid
from gsrecon.synth.truth import roof_planes
from helpers import plane, scan


def _truth(roof, footprint, seed):
    """A building of the synthetic town (no chimney/dormer), its exact footprint and roof height field."""
    rng = np.random.default_rng(seed)
    spec = make_building("b", (0.0, 0.0), 12.0, roof, footprint, lambda xy: np.zeros(len(xy)), rng,
                         chimney_p=0.0, dormer_p=0.0, green_p=0.0)
    wings = [shapely.Polygon(p.corners) for p in spec.wings]
    fp = shapely.union_all(wings)

    def z(xy):
        out = np.full(len(xy), -np.inf)
        for w, p in zip(wings, spec.wings):
            inside = shapely.contains_xy(w.buffer(1e-9), xy[:, 0], xy[:, 1])
            out[inside] = np.maximum(out[inside], p.roof_z(xy[inside]))
        return out

    return spec, fp, z


def _scan(fp, z, rng, density=12.0, noise=0.03):
    xmin, ymin, xmax, ymax = fp.bounds
    return scan(fp.bounds, int(density * (xmax - xmin) * (ymax - ymin)), z, rng, noise, inside=fp)


def _solid(fp, pts, z_base):
    m = lod22_solid("b", fp, z_base, thin_xy(pts, BuildingsConfig().thin_cell_m))
    assert m.solid is not None, m.note
    return m.partition, m.planes, m.solid


CASES = [("gable", "L", 1), ("hip", "L", 2), ("gable", "T", 3), ("hip", "U", 4), ("gable", "U", 5), ("flat", "T", 6)]


@pytest.mark.parametrize("roof, footprint, seed", CASES)
def test_non_convex_roofs_come_out_as_their_sloped_faces(roof, footprint, seed):
    spec, fp, z = _truth(roof, footprint, seed)
    rng = np.random.default_rng(seed)
    pts = _scan(fp, z, rng)
    part, pl, solid = _solid(fp, pts, spec.base_z)
    assert check_solid(solid) == []
    # the model's roof against the true roof over the whole footprint
    xy = _scan(fp, z, rng, density=4.0, noise=0.0)[:, :2]
    k = part.plane_of(xy)
    assert (k >= 0).mean() > 0.99
    ok = k >= 0
    err = np.abs(np.array([plane_z(*pl[kk], p[None])[0] for kk, p in zip(k[ok], xy[ok])]) - z(xy[ok]))
    assert np.median(err) < 0.05 and (err > 0.3).mean() < 0.03
    # sloped faces, not steps: the mesh's volume is the true one within 1 %
    area = fp.area
    true_vol = float(np.mean(z(xy) - spec.base_z)) * area
    assert solid_to_trimesh(solid).volume == pytest.approx(true_vol, rel=0.02)


@pytest.mark.parametrize("roof, footprint, seed", CASES)
def test_non_convex_roof_faces_match_the_truth(roof, footprint, seed):
    """Face for face against the truth. On the gable T the wing's ridge ends 0.29 m below the main
    ridge, and each face of the main roof is one face whose halves either side of the wing are joined by
    a strip (0.15 m²) across the wing's ridge end. The strips lie between two valleys that run parallel,
    0.29 m apart (one wing face with the near main face, the other wing face with the far one): the
    partition must keep the two lines (``merge_close_edges``), or the halves come out as two faces."""
    spec, fp, z = _truth(roof, footprint, seed)
    pts = _scan(fp, z, np.random.default_rng(seed))
    _, _, solid = _solid(fp, pts, spec.base_z)
    gt = roof_planes(types.SimpleNamespace(buildings=[union_solid(spec)]))
    m = plane_matches(roof_planes_of(solid, "b", len(pts)), gt)
    assert m["recall"] >= 0.8 and m["precision"] >= 0.8, m


@pytest.mark.parametrize("gap_m, sloped_apart_m, planes", [(0.0, 0.0, 1), (0.002, 0.0, 1), (0.002, 0.3, 2),
                                                             (0.05, 0.0, 2)])
def test_pieces_of_one_roof_plane_that_touch_are_one_plane(gap_m, sloped_apart_m, planes):
    """Two triangles of a 29° plane either side of a wing, meeting at a point (``gap_m`` apart: where the
    partition's lines cross almost at one point, the pieces of a plane meet at two nodes a millimetre or two
    apart), their vertices on the file's 1 mm grid: one plane in ``planes.json``, as the ground truth has
    them. A piece 0.3 m off the plane, or 5 cm away, stays a plane of its own."""
    from gsrecon.core.io.cityjson import BuildingSolid

    n = np.array([0.0, -math.sin(math.radians(29.0)), math.cos(math.radians(29.0))])

    def z(x, y, off=0.0):
        return (8.0 - n[1] * y) / n[2] + off

    left = [(2.0, 0.0), (10.0, 9.3), (2.0, 9.3)]
    right = [(10.0 + gap_m, 9.3), (18.0, 0.0), (18.0, 9.3)]
    verts = [(x, y, z(x, y)) for x, y in left] + [(x, y, z(x, y, sloped_apart_m)) for x, y in right]
    solid = BuildingSolid("b", np.round(np.asarray(verts), 3), [[[0, 1, 2]], [[3, 4, 5]]], ["RoofSurface"] * 2)
    out = roof_planes_of(solid, "b", 100)
    assert len(out) == planes
    if planes == 1:
        assert out[0]["area_m2"] == pytest.approx(2 * 0.5 * 8 * 9.3 / n[2], rel=1e-3)
        assert _polygon_of(out[0]).area == pytest.approx(2 * 0.5 * 8 * 9.3, rel=1e-3)   # both pieces, in plan


def _polygon_of(plane_row):
    from gsrecon.eval.buildings import _polygon

    return _polygon(plane_row["polygon"])


@pytest.mark.parametrize("kind", ["gable", "hip"])
def test_partition_equals_the_lower_envelope_on_a_convex_footprint(kind):
    """The reference: on one convex part the roof is the minimum of its planes (manifold3d cuts)."""
    t = math.tan(math.radians(30))
    planes = [plane([0, -t, 1], [0, 0, 6]), plane([0, t, 1], [0, 8, 6])]
    if kind == "hip":
        planes += [plane([-t, 0, 1], [0, 0, 6]), plane([t, 0, 1], [12, 0, 6])]
    fp = shapely.box(0, 0, 12, 8)
    rng = np.random.default_rng(0)
    xy = rng.uniform((0, 0), (12, 8), (1500, 2))
    zs = np.stack([plane_z(n, d, xy) for n, d in planes])
    pts = np.column_stack([xy, zs.min(axis=0)])
    labels = zs.argmin(axis=0)
    part = partition_roof(fp, planes, pts, labels)
    fast = solid_from_mesh("f", *partition_mesh(part, planes, 0.0))
    ref = roof_solid("r", fp, 0.0, planes, 20.0)
    assert check_solid(fast) == []
    assert solid_to_trimesh(fast).volume == pytest.approx(solid_to_trimesh(ref).volume, rel=1e-9)
    assert fast.semantics.count("RoofSurface") == ref.semantics.count("RoofSurface") == len(planes)
    assert fast.semantics.count("WallSurface") == ref.semantics.count("WallSurface") == 4
    assert fast.vertices[:, 2].max() == pytest.approx(6 + 4 * t, abs=5e-4)    # solids hold the file's 1 mm grid


def test_stepped_roof_gets_a_step_wall():
    fp = shapely.box(0, 0, 16, 8)
    low, high = plane([0, 0, 1], [0, 0, 6]), plane([0, 0, 1], [0, 0, 9])
    rng = np.random.default_rng(1)
    xy = rng.uniform((0, 0), (16, 8), (1500, 2))
    labels = (xy[:, 0] > 7.0).astype(int)               # the upper level starts at x = 7
    pts = np.column_stack([xy, np.where(labels == 1, 9.0, 6.0) + rng.normal(0, 0.02, len(xy))])
    part = partition_roof(fp, [low, high], pts, labels)
    assert [e.kind for e in part.edges] == ["step"]
    solid = solid_from_mesh("s", *partition_mesh(part, [low, high], 0.0))
    assert check_solid(solid) == []
    vol = solid_to_trimesh(solid).volume
    assert vol == pytest.approx(7.0 * 8 * 6 + 9.0 * 8 * 9, rel=0.01)     # the step within ~0.1 m of x = 7
    assert solid.semantics.count("RoofSurface") == 2 and solid.semantics.count("WallSurface") == 5


def _stepped_points(levels, rng, n=1500, shadow=None):
    """Points over the 16 x 8 m box with the flat levels ``levels`` [(x from, height)], labelled by level;
    ``shadow`` (x0, x1): no point there (the strip a wall hides from the scanner)."""
    xy = rng.uniform((0, 0), (16, 8), (n, 2))
    if shadow is not None:
        xy = xy[(xy[:, 0] < shadow[0]) | (xy[:, 0] > shadow[1])]
    labels = np.zeros(len(xy), dtype=int)
    for k, (x0, _) in enumerate(levels):
        labels[xy[:, 0] > x0] = k
    z = np.array([h for _, h in levels])[labels]
    return np.column_stack([xy, z + rng.normal(0, 0.02, len(xy))]), labels


def test_a_step_whose_lower_roof_lies_in_the_wall_s_shadow_is_a_step():
    """Beside a 3 m wall the scanner misses 1.2 m of the lower roof: the two levels' points are farther
    apart than ``neighbour_m``, and are still neighbours across the shadow, the wall on the upper edge."""
    fp = shapely.box(0, 0, 16, 8)
    low, high = plane([0, 0, 1], [0, 0, 6]), plane([0, 0, 1], [0, 0, 9])
    pts, labels = _stepped_points([(-1, 6.0), (7.0, 9.0)], np.random.default_rng(1), shadow=(5.8, 7.0))
    part = partition_roof(fp, [low, high], pts, labels)
    assert [(e.i, e.j, e.kind) for e in part.edges] == [(0, 1, "step")]
    solid = solid_from_mesh("s", *partition_mesh(part, [low, high], 0.0))
    assert check_solid(solid) == []
    assert solid_to_trimesh(solid).volume == pytest.approx(7.0 * 8 * 6 + 9.0 * 8 * 9, rel=0.01)
    with pytest.raises(ConfigError):
        PartitionConfig(shadow_deg=90)
    # with no shadow allowance the levels are no neighbours: one plane over the whole footprint
    alone = partition_roof(fp, [low, high], pts, labels, PartitionConfig(shadow_deg=0))
    assert alone.edges == [] and len(alone.regions) == 1


def test_a_step_seen_over_a_short_piece_runs_along_the_footprint():
    """Most of the lower roof lies in the wall's shadow (gone 4 m out from it, farther than a shadow
    reaches), but for a corner 0.6 m wide where the scanner saw up to the wall: the two levels' close
    pairs there span about a metre each way, and say nothing of the wall's direction. The wall runs along
    the footprint's side, across the way from the upper level's points to the lower's."""
    fp = shapely.box(0, 0, 16, 8)
    low, high = plane([0, 0, 1], [0, 0, 6]), plane([0, 0, 1], [0, 0, 9])
    pts, labels = _stepped_points([(-1, 6.0), (7.0, 9.0)], np.random.default_rng(5), n=3000)
    hidden = (labels == 0) & (pts[:, 0] > 3.0) & (pts[:, 1] > 0.6)
    pts, labels = pts[~hidden], labels[~hidden]
    part = partition_roof(fp, [low, high], pts, labels)
    steps = [e for e in part.edges if e.kind == "step"]
    assert len(steps) == 1
    assert abs(float(steps[0].direction @ [0.0, 1.0])) > 0.999
    assert steps[0].point[0] == pytest.approx(7.0, abs=0.3)


def test_planes_with_a_roof_between_them_are_no_neighbours_across_it():
    """Three levels, the middle one 1.5 m wide: the outer two are within a shadow's reach of each other,
    but the middle roof's points lie between, so they border it and not each other."""
    fp = shapely.box(0, 0, 16, 8)
    levels = [(-1, 6.0), (6.0, 7.5), (7.5, 9.0)]
    planes = [plane([0, 0, 1], [0, 0, h]) for _, h in levels]
    pts, labels = _stepped_points(levels, np.random.default_rng(2), n=3000)
    part = partition_roof(fp, planes, pts, labels)
    assert sorted((e.i, e.j) for e in part.edges) == [(0, 1), (1, 2)]
    assert all(e.kind == "step" for e in part.edges)


def test_planes_of_other_slopes_are_no_neighbours_across_a_gap():
    """Round a mansard's corner two steep faces come within a shadow's reach of each other, the height
    between their planes growing away from where they meet: no wall stands there, and no pair is made."""
    rng = np.random.default_rng(4)
    a = rng.uniform((0, 0), (3, 8), (300, 2))                      # rises to the east, 60 degrees
    b = rng.uniform((4.3, 0), (8, 8), (300, 2))                    # falls to the east, 60 degrees
    t = math.tan(math.radians(60))
    xyz = np.r_[np.column_stack([a, 6 + t * a[:, 0]]), np.column_stack([b, 6 + t * (8 - b[:, 0])])]
    labels = np.r_[np.zeros(300, int), np.ones(300, int)]
    planes = [plane([-t, 0, 1], [0, 0, 6]), plane([t, 0, 1], [8, 0, 6])]
    tan30 = math.tan(math.radians(30))
    assert shadow_pairs(xyz, labels, planes, 1.0, tan30, set(), math.tan(math.radians(3))) == {}
    # the same two levels made parallel (a step 1.3 m across): neighbours
    flat = [plane([0, 0, 1], [0, 0, 6]), plane([0, 0, 1], [0, 0, 9])]
    xyz_flat = np.c_[xyz[:, :2], np.where(labels == 0, 6.0, 9.0)]
    assert list(shadow_pairs(xyz_flat, labels, flat, 1.0, tan30, set(), math.tan(math.radians(3)))) == [(0, 1)]


def test_partition_bad_input():
    fp = shapely.box(0, 0, 10, 10)
    pts = np.column_stack([np.random.default_rng(0).uniform(0, 10, (100, 2)), np.full(100, 5.0)])
    with pytest.raises(InputDataError, match="no roof planes"):
        partition_roof(fp, [], pts, np.full(100, -1))
    multi = shapely.union_all([shapely.box(0, 0, 1, 1), shapely.box(5, 5, 6, 6)])
    with pytest.raises(InputDataError, match="MultiPolygon"):
        partition_roof(multi, [plane([0, 0, 1], [0, 0, 5])], pts, np.zeros(100, dtype=int))
    part = partition_roof(fp, [plane([0, 0, 1], [0, 0, 5])], pts, np.zeros(100, dtype=int))
    with pytest.raises(InputDataError, match="within 0.5 m of the base"):
        partition_mesh(part, [plane([0, 0, 1], [0, 0, 5])], 4.8)
    with pytest.raises(Exception):
        PartitionConfig(neighbour_m=0)


def test_close_parallel_edges_merge_only_when_they_join_the_same_planes():
    """Near-duplicate lines merge (a plane found twice gives its ridge twice); two parallel valleys of
    different plane pairs 0.29 m apart stay two lines."""
    t = math.tan(math.radians(30))
    a, a2 = plane([0, -t, 1], [0, 0, 6]), plane([0, -t * 1.01, 1], [0, 0.02, 6])     # one plane, fitted twice
    b, c, d = plane([0, t, 1], [0, 8, 6]), plane([-t, 0, 1], [0, 0, 6]), plane([t, 0, 1], [12, 0, 6])
    planes = [a, b, c, d, a2]
    fp = shapely.box(0, 0, 12, 8)
    x = np.array([1.0, 0.0])
    ridge, again = Edge(0, 1, "meet", np.array([0, 4.0]), x, 100), Edge(4, 1, "meet", np.array([0, 4.1]), x, 50)
    valley = Edge(0, 2, "meet", np.array([0, 2.0]), x, 80)
    other = Edge(1, 3, "meet", np.array([0, 2.29]), x, 60)        # parallel, 0.29 m off, other planes
    kept = merge_close_edges([ridge, again, valley, other], fp, 3.0, 0.3, planes)
    assert [(e.i, e.j) for e in kept] == [(0, 1), (0, 2), (1, 3)]
    assert len(merge_close_edges([ridge, again, valley, other], fp, 3.0, 0.3)) == 2   # by geometry alone: merged


def test_pinched_vertex_is_relabelled():
    """Four quadrant cells whose roofs alternate high, low, high, low around the centre: the solid would
    touch itself along the vertical edge there (not a manifold); fix_pinches relabels one cell."""
    fp = shapely.box(0, 0, 10, 10)
    cells = [shapely.box(0, 0, 5, 5), shapely.box(5, 0, 10, 5), shapely.box(5, 5, 10, 10), shapely.box(0, 5, 5, 10)]
    planes = [plane([0, 0, 1], [0, 0, 10]), plane([0, 0, 1], [0, 0, 5])]
    lab = np.array([0, 1, 0, 1])
    pinched = RoofPartition(cells, lab, [])
    assert check_solid(solid_from_mesh("p", *partition_mesh(pinched, planes, 0.0)))    # the test can fail
    fixed = fix_pinches(fp, cells, lab, planes)
    assert (fixed != lab).sum() == 1
    solid = solid_from_mesh("f", *partition_mesh(RoofPartition(cells, fixed, []), planes, 0.0))
    assert check_solid(solid) == []


@pytest.mark.parametrize("apart_m, relabelled", [(8e-7, 0), (2e-3, 1)])
def test_roofs_micrometres_apart_at_a_vertex_are_no_pinch(apart_m, relabelled):
    """Four quadrant cells of two sloped planes, alternating, that meet at the centre ``apart_m`` apart: lines
    crossing almost at one point leave the planes of the cells around the merged vertex micrometres apart
    there (a tiny town's L-shaped gable lost a 20 m² face to this and fell back to a box). Such a vertex is no
    pinch and its solid is valid as it is; two millimetres apart it is a pinch, and one cell is relabelled."""
    fp = shapely.box(0, 0, 10, 10)
    cells = [shapely.box(0, 0, 5, 5), shapely.box(5, 0, 10, 5), shapely.box(5, 5, 10, 10), shapely.box(0, 5, 5, 10)]
    planes = [plane([-0.2, 0, 1], [5, 5, 7.0]), plane([0, 0.2, 1], [5, 5, 7.0 + apart_m])]
    lab = np.array([0, 1, 0, 1])
    fixed = fix_pinches(fp, cells, lab, planes)
    assert (fixed != lab).sum() == relabelled
    assert check_solid(solid_from_mesh("p", *partition_mesh(RoofPartition(cells, fixed, []), planes, 0.0))) == []


def _many_lines():
    """An L-shaped footprint with a hole, cut by 16 lines (two through its inner corner): its cells."""
    from gsrecon.geom.roofs import arrangement

    fp = shapely.Polygon([(0, 0), (20, 0), (20, 9), (11, 9), (11, 16), (0, 16)],
                         [[(3, 3), (6, 3), (6, 6), (3, 6)]])
    rng = np.random.default_rng(5)
    lines = []
    for _ in range(14):
        a = rng.uniform(0, math.pi)
        lines.append(Edge(0, 1, "meet", rng.uniform([0, 0], [20, 16]), np.array([math.cos(a), math.sin(a)]), 10))
    lines += [Edge(0, 1, "step", np.array([11.0, 0.0]), np.array([0.0, 1.0]), 10),
              Edge(0, 1, "step", np.array([0.0, 9.0]), np.array([1.0, 0.0]), 10)]
    return fp, arrangement(fp, lines)


LEVELS = [plane([0, 0, 1], [0, 0, h]) for h in (5.0, 6.0, 7.0, 8.0)]    # four level roofs


def _quartered(planes):
    """The cells of :func:`_many_lines` and their partition into the footprint's quarters, one plane each
    (the heights go round the middle, so no vertex pinches)."""
    fp, cells = _many_lines()
    c = np.array([cell.representative_point().coords[0] for cell in cells])
    lab = np.array([0, 1, 3, 2])[(c[:, 0] > 10).astype(int) + 2 * (c[:, 1] > 8)]
    return cells, RoofPartition(cells, fix_pinches(fp, cells, lab, planes), [])


@pytest.mark.parametrize("sloped", [False, True])
def test_the_mesh_over_merged_regions_is_the_mesh_over_the_cells(sloped):
    """partition_mesh meshes each region (the cells of one plane merged) where the reference meshes every
    cell: on a footprint with a hole cut into many cells by 16 lines, four planes over its quarters (level
    at four heights, or sloped so that neighbours cross), the two solids are valid and enclose the same
    volume with the same faces, from fewer triangles."""
    if sloped:
        planes = [plane([0.1, 0.05, 1], [0, 0, 6]), plane([-0.1, 0.0, 1], [0, 0, 7]),
                  plane([0.0, -0.12, 1], [0, 0, 8]), plane([0.05, 0.1, 1], [0, 0, 6.5])]
    else:
        planes = LEVELS
    cells, part = _quartered(planes)
    assert len(cells) > 60 and len(part.regions) == 4
    merged = solid_from_mesh("m", *partition_mesh(part, planes, 0.0))
    by_cells = solid_from_mesh("c", *partition_mesh(part, planes, 0.0, by_cells=True))
    assert check_solid(merged) == [] and check_solid(by_cells) == []
    assert solid_to_trimesh(merged).volume == pytest.approx(solid_to_trimesh(by_cells).volume, rel=1e-6)
    assert sorted(merged.semantics) == sorted(by_cells.semantics)
    assert len(partition_mesh(part, planes, 0.0)[1]) < len(partition_mesh(part, planes, 0.0, by_cells=True)[1])


def test_a_region_mesh_that_fails_its_check_is_made_again_over_the_cells(monkeypatch):
    """checked_solid takes the cells' mesh where the regions' solid fails its check (a region's outline can
    carry a slit the cells close), and says why where both fail."""
    import gsrecon.geom.model as M

    planes = LEVELS
    _, part = _quartered(planes)
    real = M.partition_mesh
    asked = []

    def torn(part, planes, z_base, min_height_m=0.5, by_cells=False):       # the regions' mesh, one triangle short
        asked.append(by_cells)
        v, t = real(part, planes, z_base, min_height_m, by_cells=by_cells)
        return (v, t) if by_cells else (v, t[1:])

    monkeypatch.setattr(M, "partition_mesh", torn)
    got = M.checked_solid("b", part, planes, 0.0)
    assert asked == [False, True] and got.solid is not None and check_solid(got.solid) == []
    monkeypatch.setattr(M, "partition_mesh", lambda *a, **k: (lambda v, t: (v, t[1:]))(*real(*a, **k)))
    bad = M.checked_solid("b", part, planes, 0.0)
    assert bad.solid is None and "valid solid" in bad.why


def test_vertex_rings_order_the_cells_around_each_vertex_as_their_pieces_of_a_small_disk_do():
    """The cells' angular order around every vertex, from the bisectors of their corners (the fast way),
    against the centroids of their pieces of a 5 cm disk (the reference), on an L-shaped footprint with a
    hole, cut by many lines: the same cycle wherever the disk's pieces are sectors (no cell edge at the
    vertex shorter than the disk's radius, the outline on the vertex or farther than the radius)."""
    from gsrecon.geom.roofpartition import GAP_RADIUS_M, vertex_rings, vertex_rings_by_disks

    fp, cells = _many_lines()
    fast, ref = vertex_rings(fp, cells), vertex_rings_by_disks(fp, cells)

    def collapsed(order):                      # a cell listed twice in a row is one corner
        return [c for i, c in enumerate(order) if c != order[i - 1]]

    def sectors(v):
        p = shapely.Point(v)
        if GAP_RADIUS_M * 0.999 < fp.boundary.distance(p) < GAP_RADIUS_M * 1.001 or \
                1e-6 < fp.boundary.distance(p) < GAP_RADIUS_M:
            return False
        for c in cells:
            ring = np.asarray(c.exterior.coords)[:-1]
            d = np.hypot(*(ring - v).T)
            if (d < 1e-6).any():
                k = int(np.argmin(d))
                if min(np.hypot(*(ring[k - 1] - ring[k])), np.hypot(*(ring[(k + 1) % len(ring)] - ring[k]))) \
                        < GAP_RADIUS_M:
                    return False
        return True

    ref = {v: collapsed(o) for v, o in ref.items() if len(collapsed(o)) >= 4}
    checked = 0
    assert set(ref) <= set(fast)
    for v, order in ref.items():
        if not sectors(v):
            continue
        mine = collapsed(fast[v])
        assert len(mine) == len(order) and any(order[i:] + order[:i] == mine for i in range(len(order))), v
        checked += 1
    assert len(cells) > 60 and checked > 40
    assert any(-1 in fast[v] for v in fast)             # the outside takes part


def test_chimney_becomes_a_box_on_the_roof():
    rng = np.random.default_rng(11)
    spec = make_building("b", (0.0, 0.0), 12.0, "gable", "rect", lambda xy: np.zeros(len(xy)), rng,
                         chimney_p=1.0, dormer_p=0.0, green_p=0.0)
    [chimney] = [p for p in spec.parts if p.kind == "chimney"]
    fp = shapely.Polygon(spec.wings[0].corners)
    parts = [(shapely.Polygon(p.corners).buffer(1e-9), p) for p in spec.parts]

    def z(xy):
        out = np.full(len(xy), -np.inf)
        for poly, p in parts:
            inside = shapely.contains_xy(poly, xy[:, 0], xy[:, 1])
            out[inside] = np.maximum(out[inside], p.roof_z(xy[inside]))
        return out

    pts = _scan(fp, z, rng, density=12.0)
    m = lod22_solid("b", fp, spec.base_z, thin_xy(pts, BuildingsConfig().thin_cell_m))
    assert m.solid is not None and check_solid(m.solid) == [] and m.chimneys == 1, m.note
    top = chimney.planes[0].c0
    truth = shapely.Polygon(chimney.corners)
    flat = [shapely.Polygon(m.solid.vertices[f[0]][:, :2]) for f, sem in zip(m.solid.faces, m.solid.semantics)
            if sem == "RoofSurface" and np.ptp(m.solid.vertices[f[0]][:, 2]) < 1e-6
            and abs(m.solid.vertices[f[0]][0, 2] - top) < 0.1]
    assert len(flat) == 1
    # a 0.7 m chimney top holds ~6 lidar points: its box is where the chimney is and about its size
    # (IoU 0.35 here), not its exact outline
    assert flat[0].intersection(truth).area / flat[0].union(truth).area > 0.3
    # without chimneys the same roof has just its two gable faces
    m0 = lod22_solid("b", fp, spec.base_z, thin_xy(pts, BuildingsConfig().thin_cell_m),
                     Lod22Config(chimneys=ChimneyConfig(min_points=0)))
    assert m0.chimneys == 0 and m0.solid.semantics.count("RoofSurface") == 2


@pytest.mark.parametrize("block", [256, 7, 1])
def test_boundary_jumps_are_the_pairwise_integrals(monkeypatch, block):
    """Every pair of neighbouring cells at once from the segments their rings share, against one GEOS
    intersection of two cells' boundaries and 5 samples per line part at a time (the slow reference), on a
    small arrangement and on one of many lines; summed in blocks of ``block`` pairs."""
    from gsrecon.geom import roofs
    from gsrecon.geom.roofs import arrangement

    monkeypatch.setattr(roofs, "JUMP_PAIRS", block)

    fp = shapely.Polygon([(0, 0), (12, 0), (12, 8), (6, 8), (6, 12), (0, 12)])
    edges = [Edge(0, 1, "step", np.array([6.0, 0.0]), np.array([0.0, 1.0]), 10),
             Edge(0, 2, "meet", np.array([0.0, 4.0]), np.array([1.0, 0.0]), 10)]
    planes = [(np.array([0.0, 0.0, 1.0]), -6.0), (np.array([0.0, -0.5, 1.0]) / np.sqrt(1.25), -7.0),
              (np.array([0.3, 0.0, 1.0]) / np.sqrt(1.09), -5.0)]
    small = arrangement(fp, edges)
    assert len(small) == 4
    for cells in (small, _many_lines()[1]):
        _check_jumps(cells, planes)


def _check_jumps(cells, planes):
    from gsrecon.geom.roofs import _boundary_jumps, plane_z

    fast = _boundary_jumps(cells, planes, 1.0)
    ref = {}
    for a, cell in enumerate(cells):
        for b in range(a + 1, len(cells)):
            if not cell.touches(cells[b]):
                continue
            line = cell.boundary.intersection(cells[b].boundary)
            if line.length < 1e-6:
                continue
            xy = np.concatenate([shapely.get_coordinates(shapely.line_interpolate_point(g, np.linspace(0, 1, 5),
                                                                                       normalized=True))
                                 for g in shapely.get_parts(line) if g.length > 0])
            z = np.stack([plane_z(n, d, xy) for n, d in planes])
            ref[a, b] = np.minimum(np.abs(z[:, None] - z[None]), 1.0).mean(axis=2) * line.length
    assert sorted(fast) == sorted(ref) and len(ref) >= 4
    for k in ref:
        np.testing.assert_allclose(fast[k], ref[k], rtol=1e-12, atol=1e-12)


def test_icm_looks_again_only_at_cells_whose_neighbours_changed_and_ends_where_looking_at_all_does():
    """The cell labels of iterated conditional modes, looking again only at the cells whose neighbours
    changed, against looking at every cell every sweep: the same labels on random cell graphs whose
    smoothness terms make many sweeps."""
    from gsrecon.geom.roofs import icm

    rng = np.random.default_rng(0)
    swept = []
    for _ in range(30):
        n, p = int(rng.integers(20, 200)), int(rng.integers(2, 12))
        pairs = {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(3 * n)}
        nb = [[] for _ in range(n)]
        js = [[] for _ in range(n)]
        for a, b in sorted(pairs):
            j = rng.uniform(0, 1, (p, p)) * (1 - np.eye(p)) * rng.uniform(0.5, 3)
            for u, v, jj in ((a, b, j), (b, a, j.T)):
                nb[u].append(v)
                js[u].append(jj)
        data = rng.uniform(0, 2, (n, p))
        wj = [np.stack(j) if j else np.zeros((0, p, p)) for j in js]
        nb = [np.array(b, dtype=np.int64) for b in nb]
        start = data.argmin(axis=1)
        fast, ref = icm(data, wj, nb, start.copy()), icm(data, wj, nb, start.copy(), every_cell=True)
        np.testing.assert_array_equal(fast, ref)
        swept.append(not np.array_equal(fast, start))
    assert sum(swept) >= 20          # the labels moved: the sweeps did something to compare


def test_a_plane_too_near_the_base_is_dropped_and_the_variant_tried_again(monkeypatch):
    """When one plane of a variant comes within 0.5 m of the base over a cell, the solid fails on it alone:
    the variant is tried again without that plane (at most MAX_LOW_PLANE_DROPS times), where the building
    used to fall back to a box. The check is stubbed to refuse the partitions that hold the gable's south
    face, as a plane extrapolated to the ground would."""
    import gsrecon.geom.lod22 as L
    from gsrecon.geom.model import Checked, checked_solid

    spec, fp, z = _truth("gable", "rect", 7)
    pts = thin_xy(_scan(fp, z, np.random.default_rng(7)), BuildingsConfig().thin_cell_m)
    found = L.grow_roof_planes(pts, L.RoofPlaneConfig())
    south = max(range(len(found)), key=lambda k: -found[k].normal[1])   # the face whose normal points south
    refused = []

    def stub(bid, part, planes, z_base, **kw):
        for k, (n, _) in enumerate(planes):
            if np.allclose(n, found[south].normal):
                refused.append(k)
                return Checked(None, None, f"did not make a solid (roof plane {k} comes within 0.5 m of the base)", k)
        return checked_solid(bid, part, planes, z_base, **kw)

    monkeypatch.setattr(L, "checked_solid", stub)
    m = L.lod22_solid("b", fp, 0.0, pts, Lod22Config(), found=found)
    assert refused and m.solid is not None and m.solid.lod == "2.2", m.note
    assert not any(np.allclose(n, found[south].normal) for n, _ in m.planes)
    monkeypatch.setattr(L, "MAX_LOW_PLANE_DROPS", 0)
    m = L.lod22_solid("b", fp, 0.0, pts, Lod22Config(), found=found)
    assert m.solid is None and "comes within 0.5 m of the base" in m.note


def test_a_building_in_a_national_grid_gets_the_faces_it_gets_at_the_origin():
    """Coordinates of 10^6 m (LV95, RD, UTM northings): the mesh's coplanar triangles still make one face
    each, as at the origin, not one face per triangle whose plane offset n.x differs in its last bits."""
    spec, fp, z = _truth("hip", "U", 4)
    pts = _scan(fp, z, np.random.default_rng(4))
    shift = np.array([2_600_000.0, 1_200_000.0, 500.0])
    _, _, here = _solid(fp, pts, spec.base_z)
    _, _, there = _solid(shapely.affinity.translate(fp, *shift[:2]), pts + shift, spec.base_z + shift[2])
    assert check_solid(there) == []
    assert sorted(here.semantics) == sorted(there.semantics)
    gt = roof_planes(types.SimpleNamespace(buildings=[union_solid(spec)]))
    assert here.semantics.count("RoofSurface") == len(gt)
