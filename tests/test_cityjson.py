import json

import numpy as np
import pytest

from gsrecon.core.io.cityjson import BuildingSolid, read_cityjson, validate_cityjson, write_cityjson

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
# outward CCW rings
CUBE_F = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
CUBE_S = ["GroundSurface", "RoofSurface", "WallSurface", "WallSurface", "WallSurface", "WallSurface"]


def cube(faces=CUBE_F, sem=CUBE_S, offset=(0, 0, 0)):
    return BuildingSolid("b1", CUBE_V * 10 + offset, faces, sem[: len(faces)], {"roofType": "flat"})


def test_cube_is_valid_and_round_trips(tmp_path):
    write_cityjson(tmp_path / "c.city.json", [cube(offset=(2_600_000, 1_200_000, 400))])
    assert validate_cityjson(tmp_path / "c.city.json") == []
    (b,) = read_cityjson(tmp_path / "c.city.json")
    assert b.id == "b1" and b.semantics == CUBE_S and b.attributes == {"roofType": "flat"}
    np.testing.assert_allclose(np.sort(b.vertices, axis=0), np.sort(CUBE_V * 10 + [2_600_000, 1_200_000, 400], axis=0))


def test_open_shell_is_reported(tmp_path):
    write_cityjson(tmp_path / "c.city.json", [cube(CUBE_F[:-1])])
    problems = validate_cityjson(tmp_path / "c.city.json")
    assert any("watertight" in p for p in problems)


def test_inward_shell_is_reported(tmp_path):
    flipped = [[ring[::-1] for ring in f] for f in CUBE_F]
    write_cityjson(tmp_path / "c.city.json", [cube(flipped)])
    assert any("inwards" in p for p in validate_cityjson(tmp_path / "c.city.json"))


def test_one_flipped_face_is_reported(tmp_path):
    faces = [f for f in CUBE_F]
    faces[1] = [faces[1][0][::-1]]
    write_cityjson(tmp_path / "c.city.json", [cube(faces)])
    assert any("oriented" in p or "watertight" in p for p in validate_cityjson(tmp_path / "c.city.json"))


def test_schema_violations(tmp_path):
    write_cityjson(tmp_path / "c.city.json", [cube()])
    doc = json.loads((tmp_path / "c.city.json").read_text())
    doc["version"] = "1.1"
    doc["CityObjects"]["b1"]["geometry"][0]["lod"] = "high"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    problems = validate_cityjson(tmp_path / "bad.json")
    assert any("version" in p for p in problems) and any("lod" in p or "geometry" in p for p in problems)
    doc = json.loads((tmp_path / "c.city.json").read_text())
    doc["CityObjects"]["b1"]["geometry"][0]["boundaries"][0][0][0][0] = 999
    (tmp_path / "bad2.json").write_text(json.dumps(doc))
    assert any("vertex index 999" in p for p in validate_cityjson(tmp_path / "bad2.json"))
    doc = json.loads((tmp_path / "c.city.json").read_text())
    doc["CityObjects"]["b1"]["geometry"][0]["semantics"]["values"] = [[0, 1]]
    (tmp_path / "bad3.json").write_text(json.dumps(doc))
    assert any("semantic values" in p for p in validate_cityjson(tmp_path / "bad3.json"))


def test_convex_faces_fan_as_the_constrained_delaunay_reference_covers_them():
    from gsrecon.core.io.cityjson import _cdt_triangles, _strictly_convex, face_rings_2d, triangulate_face

    rng = np.random.default_rng(5)
    for _ in range(20):
        # a convex polygon (points on an ellipse) on a random tilted plane
        k = int(rng.integers(4, 9))
        t = np.sort(rng.uniform(0, 2 * np.pi, k))
        xy = np.column_stack([3 * np.cos(t), 2 * np.sin(t)])
        a, b = rng.normal(size=2) * 0.4
        v = np.column_stack([xy, a * xy[:, 0] + b * xy[:, 1] + 5.0])
        face = [list(range(k))]
        rings = face_rings_2d(v, face)
        assert _strictly_convex(rings[0])
        fan, ref = triangulate_face(v, face), _cdt_triangles(face, rings)     # fast path, GEOS reference
        assert len(fan) == len(ref) == k - 2

        def area_normal(tris):
            p = v[np.asarray(tris)]
            return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]).sum(axis=0)

        np.testing.assert_allclose(area_normal(fan), area_normal(ref), atol=1e-9)   # same area, same side
    # a vertex on an edge (collinear) or a concave ring goes to the reference
    square = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], float)
    assert not _strictly_convex(face_rings_2d(square, [[0, 1, 2, 3, 4]])[0])
    assert len(triangulate_face(square, [[0, 1, 2, 3, 4]])) == 3
    ell = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float)
    assert not _strictly_convex(face_rings_2d(ell, [list(range(6))])[0])
    assert len(triangulate_face(ell, [list(range(6))])) == 4
    # a star polygon turns left at every vertex, twice around: neither convex nor simple
    t = np.arange(5) * 4 * np.pi / 5
    star = np.column_stack([np.cos(t), np.sin(t), np.zeros(5)])
    assert not _strictly_convex(face_rings_2d(star, [list(range(5))])[0])


def test_the_convex_shortcut_of_the_simple_face_test_agrees_with_geos():
    """``check_solid``'s face test skips GEOS for a single strictly convex ring: GEOS says valid for each of
    them; a star polygon, a bow tie and a collinear ring are asked of GEOS (and the first two fail)."""
    import shapely

    from gsrecon.core.io.cityjson import _face_is_simple, _strictly_convex, face_rings_2d

    rng = np.random.default_rng(8)
    for _ in range(20):
        k = int(rng.integers(3, 9))
        t = np.sort(rng.uniform(0, 2 * np.pi, k))
        v = np.column_stack([3 * np.cos(t), 2 * np.sin(t), rng.normal() * np.cos(t) + 4.0])
        face = [list(range(k))]
        rings = face_rings_2d(v, face)
        if _strictly_convex(rings[0]):
            assert _face_is_simple(face, rings) and shapely.Polygon(rings[0]).is_valid
    t = np.arange(5) * 4 * np.pi / 5
    star = np.column_stack([np.cos(t), np.sin(t), np.zeros(5)])
    bowtie = np.array([[0, 0, 0], [3, 3, 0], [3, 0, 0], [0, 1, 0]], float)    # lobes of unequal area
    for v, expect in [(star, False), (bowtie, False), (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], float), True)]:
        face = [list(range(len(v)))]
        rings = face_rings_2d(v, face)
        assert _face_is_simple(face, rings) is expect


def test_a_face_with_a_repeated_vertex_triangulates():
    """A roof face whose ring repeats a vertex (an edge of no length, as a partition can leave it: a roof of
    town 405's lidar, its ring in its plane as `face_rings_2d` gave it): the repeated vertex splits no edge,
    and the face triangulates into its area. It had recursed until Python's limit."""
    from gsrecon.core.io.cityjson import triangulate_face

    ring = np.array([[10.581, 7.741168473965369], [10.099, 7.040967074366652], [10.099, 7.040967074366652],
                     [11.581, 7.040967074366652], [11.581, 7.741168473965369]])
    face = [[12, 10, 10, 11, 13]]
    v = np.zeros((14, 3))
    v[face[0], :2] = ring
    tris = triangulate_face(v, face, [ring])
    area = sum(0.5 * abs(np.cross(v[b, :2] - v[a, :2], v[c, :2] - v[a, :2])) for a, b, c in tris)
    assert area == pytest.approx(0.5 * (1.482 + 1.0) * (7.741168473965369 - 7.040967074366652), rel=1e-9)
    assert all(len(set(t)) == 3 for t in tris)


def test_a_vertex_splitting_a_shared_edge_leaves_the_shell_closed():
    """A box whose top front edge carries a vertex 0.2 mm off the straight line, outward in both faces (as
    1 mm quantisation leaves the vertices where a roof partition splits an eave): triangulated with the
    vertex, each face would make a sliver and an edge across it — four triangles on one edge. The vertex
    is put back by splitting the triangle on the edge instead: the shell is closed, its volume the box's."""
    from gsrecon.core.io.cityjson import BuildingSolid, check_solid, solid_to_trimesh

    v = np.array([[0, 0, 0], [10, 0, 0], [10, 5, 0], [0, 5, 0],              # 0-3 bottom
                  [0, 0, 3], [10, 0, 3], [10, 5, 3], [0, 5, 3],              # 4-7 top
                  [3, -0.0002, 3.0002]], float)                              # 8 on the front top edge
    # both faces on the edge convex, each fanned from an end of the edge: each would make the sliver 4-8-5
    faces = [[[0, 3, 2, 1]], [[4, 8, 5, 6, 7]], [[5, 8, 4, 0, 1]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    solid = BuildingSolid("b", v, faces, ["GroundSurface", "RoofSurface"] + ["WallSurface"] * 4)
    assert check_solid(solid) == []
    mesh = solid_to_trimesh(solid)
    assert mesh.is_watertight and mesh.volume == pytest.approx(150.0, rel=1e-4)


def test_a_file_without_buildings_reads_as_none_and_the_wind_case_refuses_it(tmp_path):
    """A site where the buildings stage found nothing (a beach) writes a CityJSON with no vertices."""
    from gsrecon.cfd.geometry import load_geometry
    from gsrecon.core.errors import InputDataError

    path = tmp_path / "buildings.city.json"
    write_cityjson(path, [])
    assert read_cityjson(path) == []
    with pytest.raises(InputDataError, match="no building"):
        load_geometry(path)


def _gable_solid():
    """A 2 x 1 x 1 m box under a gable 1 m high, its ridge from A = (1, 0, 2) to B = (1, 1, 2) through a
    third vertex C 1 mm from A (two roofs meeting along a run of collinear vertices)."""
    V = np.array([(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0), (0, 0, 1), (2, 0, 1), (2, 1, 1), (0, 1, 1),
                  (1, 0, 2), (1, 1, 2), (1, 0.001, 2)], dtype=float)
    faces = [[[0, 3, 2, 1]], [[4, 8, 10, 9, 7]], [[5, 6, 9, 10, 8]],
             [[0, 1, 5, 8, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 9, 6]], [[3, 0, 4, 7]]]
    return BuildingSolid(id="g", vertices=V, faces=faces, semantics=["GroundSurface", "RoofSurface", "RoofSurface"]
                         + ["WallSurface"] * 4)


def test_triangles_on_the_same_vertices_with_opposite_windings_cancel():
    from gsrecon.core.io.cityjson import cancelling_triangles

    # slivers: 0-2 and 3-5 on a line (a vertex 0.4 mm off it), 6-8 a real triangle of 0.5 m²
    v = np.array([(0, 0, 0), (0.001, 0, 0), (0.014, 0.0004, 0), (1, 0, 0), (1.001, 0, 0), (1.002, 0, 0),
                  (0, 0, 1), (1, 0, 1), (0, 1, 1)], dtype=float)
    tris = np.array([[0, 1, 2], [1, 0, 2], [3, 4, 5], [3, 4, 5], [2, 1, 0], [6, 7, 8], [7, 6, 8]])
    # (0 1 2) and (1 0 2) cancel; (2 1 0) winds as (1 0 2) and finds no partner left; the repeated (3 4 5)
    # winds one way twice: kept, a real defect for the check to see; (6 7 8) and (7 6 8) are two faces
    # lying on each other, not a sliver: kept
    assert cancelling_triangles(tris, v).tolist() == [True, True, False, False, False, False, False]
    assert cancelling_triangles(np.zeros((0, 3), dtype=np.int64), v).tolist() == []


def test_a_sliver_two_faces_both_cut_from_their_shared_edge_leaves_the_shell_closed(monkeypatch):
    """Two roofs meeting along a run A-C-B of nearly collinear vertices (851's mansard T without the mask:
    on the 1 mm grid, a 14 mm edge through a vertex 1 mm from its end) can both have the sliver (A, C, B) cut
    from them by their triangulations, in opposite windings: a fin on the edge A-B, used by four triangles.
    The check drops the pair (one piece of surface seen from both sides) and finds the shell closed."""
    import gsrecon.core.io.cityjson as cj

    solid = _gable_solid()
    assert cj.check_solid(solid) == []
    plain = cj.triangulate_face

    def with_sliver(vertices, face, rings2d=None):
        tris = list(plain(vertices, face, rings2d))
        if face == solid.faces[1]:
            tris.append((8, 10, 9))
        if face == solid.faces[2]:
            tris.append((9, 10, 8))
        return tris

    monkeypatch.setattr(cj, "triangulate_face", with_sliver)
    assert cj.check_solid(solid) == []
    assert cj.solid_to_trimesh(solid).volume == pytest.approx(3.0, abs=1e-3)
    # the same sliver cut from one face only is no cancelling pair: the check still sees it
    monkeypatch.setattr(cj, "triangulate_face", lambda v, f, r=None: list(plain(v, f, r)) + (
        [(8, 10, 9)] if f == solid.faces[1] else []))
    assert cj.check_solid(solid) != []
