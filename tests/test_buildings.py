import math

import numpy as np
import pytest

from gsrecon.core.io.cityjson import check_solid
from gsrecon.synth.buildings import Frame, Part, make_building, rect_corners, roof_planes, union_solid
from gsrecon.synth.config import ROOF_TYPES



def build(roof, footprint, seed=0, **kw):
    rng = np.random.default_rng(seed)
    opts = dict(chimney_p=1.0, dormer_p=1.0, green_p=0.5)
    opts.update(kw)
    spec = make_building("b1", (5.0, -3.0), 9.0, roof, footprint, lambda xy: 0.01 * xy[:, 0], rng, **opts)
    return union_solid(spec)


CASES = [(r, f) for r in ROOF_TYPES for f in ("rect", "L", "T", "U") if not (r in ("pyramid", "shed") and f != "rect")]


@pytest.mark.parametrize("roof, footprint", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_every_roof_and_footprint_is_a_valid_solid(roof, footprint, seed):
    m = build(roof, footprint, seed)
    assert check_solid(m.solid({})) == []
    # every face is planar: its vertices lie on its plane
    for rings, (n, d) in zip(m.faces, m.face_plane):
        pts = m.vertices[[i for r in rings for i in r]]
        assert np.abs(pts @ n + d).max() < 1e-6
        assert abs(np.linalg.norm(n) - 1) < 1e-9
    roofs = [i for i, s in enumerate(m.face_semantic) if s == "RoofSurface"]
    assert roofs and all(m.face_plane[i][0][2] > 0 for i in roofs)
    # one ground face at the base, everything else above it
    grounds = [i for i, s in enumerate(m.face_semantic) if s == "GroundSurface"]
    assert len(grounds) == 1
    assert m.vertices[:, 2].min() == pytest.approx(m.spec.base_z)


def test_flat_box_hand_case():
    """A 10 x 6 m box, flat roof at 9 m: 6 faces, volume 540 m^3, roof area 60 m^2."""
    f = Frame((0.0, 0.0), 0.0)
    part = Part(rect_corners(f, 5.0, 3.0), 0.0, roof_planes("flat", f, 5.0, 3.0, 9.0, None, 0.0))
    from gsrecon.synth.buildings import BuildingSpec

    m = union_solid(BuildingSpec("b", "rect", "flat", [part], 9.0, 0.0, (1, 1, 1), "flat", (1, 1, 1)))
    assert len(m.faces) == 6
    from gsrecon.core.io.cityjson import solid_to_trimesh

    assert solid_to_trimesh(m.solid({})).volume == pytest.approx(540.0)
    roof = m.face_semantic.index("RoofSurface")
    assert m.face_area[roof] == pytest.approx(60.0)
    np.testing.assert_allclose(m.face_plane[roof][0], [0, 0, 1])
    assert m.face_plane[roof][1] == pytest.approx(-9.0)


def test_gable_hand_case():
    """Gable on 12 x 8 m, eaves 6 m, pitch 30 deg: two roof planes of slope 30 deg meeting at the
    ridge height 6 + 4 tan 30, each of area 12 * 4 / cos 30."""
    f = Frame((0.0, 0.0), 0.3)
    part = Part(rect_corners(f, 6.0, 4.0), 0.0, roof_planes("gable", f, 6.0, 4.0, 6.0, None, 30.0))
    from gsrecon.synth.buildings import BuildingSpec

    m = union_solid(BuildingSpec("b", "rect", "gable", [part], 6.0, 0.0, (1, 1, 1), "tiles", (1, 1, 1)))
    roofs = [i for i, s in enumerate(m.face_semantic) if s == "RoofSurface"]
    assert len(roofs) == 2
    for i in roofs:
        assert math.degrees(math.acos(m.face_plane[i][0][2])) == pytest.approx(30.0, abs=1e-6)
        assert m.face_area[i] == pytest.approx(48 / math.cos(math.radians(30)), rel=1e-9)
    assert m.vertices[:, 2].max() == pytest.approx(6 + 4 * math.tan(math.radians(30)))
    walls = [i for i, s in enumerate(m.face_semantic) if s == "WallSurface"]
    assert len(walls) == 4  # two eave walls, two gable-end walls (pentagons)
    assert sorted(len(m.faces[i][0]) for i in walls) == [4, 4, 5, 5]


def test_hip_and_pyramid_plane_counts():
    assert sum(s == "RoofSurface" for s in build("hip", "rect", chimney_p=0).face_semantic) == 4
    assert sum(s == "RoofSurface" for s in build("pyramid", "rect", chimney_p=0).face_semantic) == 4
    assert sum(s == "RoofSurface" for s in build("shed", "rect").face_semantic) == 1
    assert sum(s == "RoofSurface" for s in build("mansard", "rect", chimney_p=0).face_semantic) == 8


def test_chimney_and_dormer_faces_are_tagged():
    m = build("gable", "rect", seed=3)
    parts = {p for p, s in zip(m.face_part, m.face_semantic) if s == "RoofSurface"}
    assert "chimney" in parts
    kinds = [p.kind for p in m.spec.parts]
    if "dormer" in kinds:
        assert "dormer" in parts


def test_chimneys_take_a_mesh_with_a_vertex_under_two_indices(monkeypatch):
    """A closed cube whose corner appears twice (two indices, one point): valid for trimesh's check, four
    open edges for manifold3d. Chimneys merge the vertices first (on swissSURFACE3D this ended in a
    ManifoldError traceback)."""
    import shapely

    from gsrecon.geom import chimneys
    from gsrecon.geom.model import RoofModel

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1],
                  [0, 0, 0]], float)
    t = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [8, 1, 5], [8, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    model = RoofModel(solid=object(), note="LoD2.2", mesh=(v, t), residual=np.zeros(1))
    # a box outside the footprint: the mesh is built, no chimney is added
    monkeypatch.setattr(chimneys, "chimney_boxes", lambda *a, **k: [(shapely.box(5, 5, 5.2, 5.2), 2.0)])
    out = chimneys.add_chimneys("b", model, np.zeros((1, 3)), shapely.box(0, 0, 1, 1), chimneys.ChimneyConfig())
    assert out.solid is model.solid and out.chimneys == 0 and out.note == "LoD2.2"


def _chimney_on_a_grid(offset, spacing=0.35, side=0.7, height=1.0, theta=0.3, jitter=0.0, rng=None):
    """A flat roof sampled on a grid of ``spacing`` (rotated by ``theta``; each point moved up to ``jitter``
    per axis), a chimney top of ``side`` at ``offset`` (building frame) standing ``height`` above it:
    points, residuals, the true top polygon, the top's points."""
    import shapely

    u, v = np.meshgrid(np.arange(-3, 3, spacing), np.arange(-3, 3, spacing))
    uv = np.c_[u.ravel(), v.ravel()]
    if jitter:
        uv = uv + rng.uniform(-jitter, jitter, uv.shape)
    inside = np.all(np.abs(uv - offset) <= side / 2, axis=1)
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    xy = uv @ R.T
    res = np.where(inside, height, 0.0)
    pts = np.c_[xy, 5.0 + res]
    o = np.asarray(offset)
    truth = shapely.Polygon((np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2 + o) @ R.T)
    return pts, res, truth, inside


def test_a_chimney_box_lies_between_its_last_point_in_and_the_roof_s_first_point_out():
    """Each side of a chimney's box lies half way between the outermost top point and the nearest roof
    point beyond it, at most half a spacing out: over random phases of a jittered scan (2-3 points a side
    on the top), every side lies between the two, and the box's plan IoU with the true top is higher than
    that of the points' range stretched to the unbiased bounds of uniform samples (range x (n+1)/(n-1))."""
    from gsrecon.geom.chimneys import ChimneyConfig, chimney_boxes

    rng = np.random.default_rng(0)
    R = np.array([[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]])
    ious, range_ious = [], []
    for du, dv in rng.uniform(0, 0.35, (40, 2)):
        pts, res, truth, inside = _chimney_on_a_grid((1.0 + du, -0.5 + dv), jitter=0.1, rng=rng)
        if inside.sum() < 3:
            continue
        (poly, top), = chimney_boxes(pts, res, 0.3, ChimneyConfig(), 0.15, spacing_m=0.35)
        assert top == pytest.approx(6.0)
        box_uv, top_uv, roof_uv = np.asarray(poly.exterior.coords) @ R, pts[inside, :2] @ R, pts[~inside, :2] @ R
        for a in (0, 1):            # the points in, the box, the roof's points beyond (across the top's width)
            b = 1 - a
            row = roof_uv[(roof_uv[:, b] >= top_uv[:, b].min()) & (roof_uv[:, b] <= top_uv[:, b].max()), a]
            lo, up = top_uv[:, a].min(), top_uv[:, a].max()
            assert max(row[row < lo].max(initial=-np.inf), lo - 0.175) - 1e-9 <= box_uv[:, a].min() < lo
            assert up < box_uv[:, a].max() <= min(row[row > up].min(initial=np.inf), up + 0.175) + 1e-9
        ious.append(poly.intersection(truth).area / poly.union(truth).area)
        n, lo, up = len(top_uv), top_uv.min(axis=0), top_uv.max(axis=0)
        half = (up - lo) * (n + 1) / (n - 1) / 2
        ref = __import__("shapely").Polygon([(lo + up) / 2 + half * c for c in ((-1, -1), (1, -1), (1, 1), (-1, 1))] @ R.T)
        range_ious.append(ref.intersection(truth).area / ref.union(truth).area)
    assert len(ious) > 30
    assert np.mean(ious) > np.mean(range_ious) + 0.03 and np.mean(np.array(ious) >= 0.5) > 0.9


def test_a_chimney_side_in_its_lidar_shadow_stays_half_a_spacing_beyond_its_last_point():
    """Where the roof beside the chimney is unseen (its lidar shadow), the side lies half a point spacing
    beyond the outermost top point, not half way to the far roof points."""
    from gsrecon.geom.chimneys import ChimneyConfig, chimney_boxes

    pts, res, truth, inside = _chimney_on_a_grid((1.0, -0.5), theta=0.0)
    shadow = (pts[:, 0] > 1.35) & (pts[:, 0] < 2.6) & (np.abs(pts[:, 1] + 0.5) < 0.6) & ~inside
    pts, res, inside = pts[~shadow], res[~shadow], inside[~shadow]
    (poly, _), = chimney_boxes(pts, res, 0.0, ChimneyConfig(), 0.15, spacing_m=0.35)
    assert poly.bounds[2] == pytest.approx(pts[inside, 0].max() + 0.175)
