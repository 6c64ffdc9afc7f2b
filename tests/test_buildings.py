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
