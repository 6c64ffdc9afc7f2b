import json

import numpy as np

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
