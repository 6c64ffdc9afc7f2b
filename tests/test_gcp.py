"""Ground control points: the gcp_list.txt format, triangulation from marks, the similarity and its checks."""

import numpy as np
import pytest

from gsrecon.core.errors import InputDataError
from gsrecon.core.similarity import Similarity, angles_to_rotation
from gsrecon.core.io.gcps import ControlPoint, gcp_list_text, read_gcp_list
from gsrecon.sfm.gcp import PlacedPoint, gcp_similarity, reprojection_px, triangulate


def test_gcp_list_round_trip_and_unnamed_lines(tmp_path):
    pts = [ControlPoint("a", np.array([1.0, 2.0, 3.0]), [("i1.jpg", 10.5, 20.25), ("i2.jpg", 11.0, 21.0)]),
           ControlPoint("b", np.array([-4.0, 5.5, 0.5]), [("i1.jpg", 100.0, 50.0)])]
    p = tmp_path / "gcp_list.txt"
    p.write_text(gcp_list_text("EPSG:32632", pts))
    crs, back = read_gcp_list(p)
    assert crs == "EPSG:32632" and list(back) == ["a", "b"]
    assert np.allclose(back["a"].xyz, [1, 2, 3]) and back["a"].observations == pts[0].observations
    # OpenDroneMap files may leave the name out: lines are grouped by their coordinates; comments are skipped
    p.write_text("WGS84 UTM 32N\n# a comment\n1 2 3 10 20 x.jpg\n1 2 3 11 21 y.jpg  # second mark\n7 8 9 1 1 x.jpg\n")
    _, back = read_gcp_list(p)
    assert sorted(len(c.observations) for c in back.values()) == [1, 2]


@pytest.mark.parametrize("text, msg", [
    ("", "empty control-point file"),
    ("1 2 3 4 5 a.jpg\n", "line 1: the first line must name the coordinate system"),
    ("EPSG:1\n1 2 3 4 a.jpg\n", "line 2: expected 'geo_x"),
    ("EPSG:1\n1 2 x 4 5 a.jpg p\n", "line 2: expected"),
    ("EPSG:1\n1 2 3 4 5 a.jpg p\n1 2 4 4 5 b.jpg p\n", "line 3: control point 'p' given two positions"),
    ("EPSG:1\n# nothing\n", "no observations"),
    ("EPSG:4326\n8.5 47.3 400 4 5 a.jpg p\n", "line 1: 'EPSG:4326' is geographic"),
    ("+proj=longlat +datum=WGS84\n8.5 47.3 400 4 5 a.jpg p\n", "is geographic"),
])
def test_bad_gcp_files_name_the_file_and_line(tmp_path, text, msg):
    p = tmp_path / "gcp_list.txt"
    p.write_text(text)
    with pytest.raises(InputDataError, match=msg) as e:
        read_gcp_list(p)
    assert str(p) in str(e.value)


def _cameras(n=5):
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    P = []
    for k in range(n):
        c = np.array([10.0 * k - 20, 5.0 * (k % 2), 60.0])
        R = np.diag([1.0, -1.0, -1.0])                       # looking straight down
        P.append(K @ np.column_stack([R, -R @ c]))
    return P


def test_triangulation_from_marks():
    P = _cameras()
    X = np.array([3.0, -4.0, 1.5])
    uv = np.array([(Pi @ np.r_[X, 1])[:2] / (Pi @ np.r_[X, 1])[2] for Pi in P])
    assert np.allclose(triangulate(P, uv), X, atol=1e-6)
    assert reprojection_px(P, uv, X).max() < 1e-6
    noisy = uv + np.random.default_rng(0).normal(0, 0.5, uv.shape)
    assert np.linalg.norm(triangulate(P, noisy) - X) < 0.3          # 0.12 m per pixel at 60 m


def test_similarity_from_control_points_and_left_out_checks():
    rng = np.random.default_rng(1)
    survey = rng.uniform(-50, 50, (6, 3)) * [1, 1, 0.1]
    T = Similarity(1.3, angles_to_rotation(0.01, -0.02, 0.8), np.array([500.0, -20.0, 3.0]))
    model = T.inverse().apply(survey)
    placed = [PlacedPoint(f"g{i}", model[i], survey[i] + rng.normal(0, 0.01, 3), 4, 0.5) for i in range(6)]
    g = gcp_similarity(placed)
    assert g.fit.transform.scale == pytest.approx(1.3, rel=1e-3)
    assert max(g.residuals_m.values()) < 0.05 and g.check_rmse_m < 0.06
    # a wrongly surveyed point shows in its left-out check far more than in its residual
    placed[2].survey_xyz = placed[2].survey_xyz + [0.0, 0.0, 1.0]
    g = gcp_similarity(placed)
    assert g.check_m["g2"] > 0.8 and g.check_m["g2"] > 1.3 * g.residuals_m["g2"]   # 0.99 m vs 0.66 m
    # three points: a fit, but nothing left to check it with
    g = gcp_similarity(placed[:3])
    assert all(v is None for v in g.check_m.values()) and g.check_rmse_m is None
