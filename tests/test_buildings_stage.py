"""The buildings stage (LoD1.2 boxes and LoD2.2), its outputs, evaluation and bad input."""

import json
import pathlib

import numpy as np
import pytest
import shapely

from gsrecon.cli import main
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.cityjson import check_solid, validate_cityjson
from gsrecon.geom.buildings import BuildingsConfig, reconstruct
from gsrecon.geom.footprint import dominant_orientation, prism, regularize, roof_solid
from helpers import no_ground, plane

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("shape, corners", [("rect", 4), ("L", 6), ("T", 8)])
def test_regularize_restores_right_angles(shape, corners):
    rng = np.random.default_rng(0)
    P = {"rect": shapely.box(0, 0, 14, 9),
         "L": shapely.union_all([shapely.box(0, 0, 20, 8), shapely.box(0, 0, 8, 15)]),
         "T": shapely.union_all([shapely.box(0, 0, 20, 7), shapely.box(7, 0, 13, 16)])}[shape]
    P = shapely.affinity.rotate(P, 23, origin=(0, 0))
    g = rng.uniform(-15, 30, (30000, 2))
    pts = g[shapely.contains_xy(P, g[:, 0], g[:, 1])]
    hull = shapely.concave_hull(shapely.MultiPoint(pts), ratio=0.3)
    r = regularize(hull, 0.5)
    assert len(r.exterior.coords) - 1 == corners
    assert r.intersection(P).area / r.union(P).area > 0.95
    ring = np.asarray(r.exterior.coords)
    assert np.degrees(dominant_orientation(ring)) == pytest.approx(23, abs=1.0)
    d = np.diff(ring, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cosines = np.abs(np.sum(d * np.roll(d, 1, axis=0), axis=1))
    assert cosines.max() < 0.02                      # every corner a right angle


def test_prism_is_valid_solid():
    b = prism("b1", shapely.Polygon([(0, 0), (10, 0), (10, 6), (4, 6), (4, 12), (0, 12)]), 100.0, 107.0)
    assert check_solid(b) == []
    assert b.semantics.count("WallSurface") == 6
    with pytest.raises(InputDataError, match="not above"):
        prism("b2", shapely.box(0, 0, 1, 1), 5.0, 5.0)


def test_roof_solid_gable_and_hip():
    t = np.tan(np.radians(30))
    gable = [plane([0, -t, 1], [0, 0, 6]), plane([0, t, 1], [0, 8, 6])]
    g = roof_solid("g", shapely.box(0, 0, 12, 8), 0.0, gable, 20.0)
    assert check_solid(g) == [] and g.lod == "2.2"
    assert g.semantics.count("RoofSurface") == 2 and g.semantics.count("WallSurface") == 4
    assert g.vertices[:, 2].max() == pytest.approx(6 + 4 * t, abs=5e-4)  # the ridge (on the file's 1 mm grid)
    hip = gable + [plane([-t, 0, 1], [0, 0, 6]), plane([t, 0, 1], [12, 0, 6])]
    h = roof_solid("h", shapely.box(0, 0, 12, 8), 0.0, hip, 20.0)
    assert check_solid(h) == [] and h.semantics.count("RoofSurface") == 4
    import trimesh

    from gsrecon.core.io.cityjson import solid_to_trimesh

    # volume of the hip: box to the eaves + the roof body (a prism with two pyramid ends)
    vol = 12 * 8 * 6 + 0.5 * 8 * 4 * t * (12 - 8) + 2 * (8 * 4 * 4 * t / 3)
    assert isinstance(solid_to_trimesh(h), trimesh.Trimesh)
    assert solid_to_trimesh(h).volume == pytest.approx(vol, rel=1e-4)     # 1 mm coordinates


@pytest.fixture(scope="module")
def town_buildings(town, tmp_path_factory):
    town = town(5, oblique_count=0, supersample=1, tls_angular_step_deg=3)
    out = tmp_path_factory.mktemp("b5") / "b"
    rc = main(["buildings", str(town / "lidar" / "als.las"), "--out", str(out), "-q", "--method", "boxes",
               "--tree-mask", str(town / "ortho" / "trees.png"), "--tree-mask-grid", str(town / "ortho" / "ortho.json")])
    return town, out, rc


def test_buildings_cli_outputs(town_buildings):
    town, out, rc = town_buildings
    assert rc == 0
    # without --ground the ground stage ran first, into OUT/ground, on the same points
    assert (out / "ground" / "ground.las").exists() and (out / "ground" / "dtm.tif").exists()
    for name in ("buildings.city.json", "buildings.obj", "buildings.stl", "footprints.geojson", "planes.json",
                 "report.json"):
        assert (out / name).exists(), name
    assert validate_cityjson(out / "buildings.city.json") == []
    rep = json.loads((out / "report.json").read_text())
    assert rep["models"] == rep["valid"] == 4
    # the synthetic lidar's 3 cm of range noise, read from its points: the tolerance keeps its 0.15 m floor
    assert 0.02 < rep["noise_m"] < 0.05 and rep["plane_distance_m"] == 0.15
    planes = json.loads((out / "planes.json").read_text())["planes"]
    assert all(p["normal"] == [0.0, 0.0, 1.0] and len(p["polygon"]) >= 4 for p in planes)
    import trimesh

    m = trimesh.load(str(out / "buildings.stl"))
    assert m.is_watertight and len(m.split()) == 4


def test_evaluate_buildings(town_buildings, tmp_path, capsys):
    town, out, _ = town_buildings
    assert main(["evaluate", "buildings", "--pred", str(out), "--gt", str(town), "--out", str(tmp_path / "m.json")]) == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert len(m["buildings"]) == 4
    assert m["mean_footprint_iou"] > 0.9 and min(r["iou"] for r in m["buildings"]) > 0.85
    # LoD1.2 boxes model every roof as one flat plane: the sloped roofs of this town are not matched
    assert m["planes"]["recall"] < 0.5
    assert m["planes"]["thresholds"] == {"angle_deg": 10.0, "offset_m": 0.5, "iou": 0.5}


def test_the_roof_planes_picture_draws_the_worst_buildings(town_buildings, tmp_path):
    import importlib.util

    town, out, _ = town_buildings
    spec = importlib.util.spec_from_file_location("plot_roof_planes", ROOT / "tools" / "plot_roof_planes.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    png = tmp_path / "planes.png"
    assert tool.main([str(out), str(town), "--worst", "2", "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert tool.main([str(out), str(town), "--building", "no-such-id", "--out", str(tmp_path / "x.png")]) == 1


def test_lod22_method(town_buildings, tmp_path):
    town, boxes, _ = town_buildings
    out = tmp_path / "b22"
    assert main(["buildings", str(town / "lidar" / "als.las"), "--out", str(out), "-q", "--method", "lod22",
                 "--ground", str(boxes / "ground"), "--tree-mask", str(town / "ortho" / "trees.png"),
                 "--tree-mask-grid", str(town / "ortho" / "ortho.json")]) == 0
    assert validate_cityjson(out / "buildings.city.json") == []
    doc = json.loads((out / "buildings.city.json").read_text())
    lods = [o["attributes"]["lod"] for o in doc["CityObjects"].values()]
    notes = [o["attributes"]["note"] for o in doc["CityObjects"].values()]
    assert "2.2" in lods and all(n for n in notes)              # every fallback says why
    assert main(["evaluate", "buildings", "--pred", str(out), "--gt", str(town), "--out", str(tmp_path / "m22.json")]) == 0
    assert main(["evaluate", "buildings", "--pred", str(boxes), "--gt", str(town), "--out", str(tmp_path / "mb.json")]) == 0
    f22 = json.loads((tmp_path / "m22.json").read_text())["planes"]["f1"]
    fb = json.loads((tmp_path / "mb.json").read_text())["planes"]["f1"]
    assert f22 > fb
    planes = json.loads((out / "planes.json").read_text())["planes"]
    sloped = [p for p in planes if p["normal"][2] < 0.99]
    for p in sloped:
        assert abs(np.linalg.norm(p["normal"]) - 1) < 1e-6 and p["normal"][2] > 0
        pts = np.asarray(p["polygon"])
        assert np.abs(pts @ np.asarray(p["normal"]) + p["d"]).max() < 1e-3


def test_bad_input(tmp_path, capsys):
    rng = np.random.default_rng(0)
    degrees = np.column_stack([8.5 + rng.uniform(0, 0.01, 500), 47.3 + rng.uniform(0, 0.01, 500),
                               rng.uniform(400, 420, 500)])
    with pytest.raises(InputDataError, match="degrees"):
        reconstruct(degrees, no_ground(len(degrees)))
    with pytest.raises(InputDataError, match="NaN"):
        reconstruct(np.full((20, 3), np.nan), no_ground(20))
    with pytest.raises(InputDataError, match="needs at least 10"):
        reconstruct(np.zeros((0, 3)), no_ground(0))
    with pytest.raises(ConfigError, match="not a method"):
        BuildingsConfig(method="mesh")
    with pytest.raises(InputDataError, match="orthophoto"):
        reconstruct(np.zeros((20, 3)) + np.arange(20)[:, None], no_ground(20), BuildingsConfig(method="lines"))
    from gsrecon.core.frames import RasterGrid

    xy = rng.uniform(0, 50, (3000, 2))
    cloud = np.column_stack([xy, np.zeros(len(xy))])
    far = RasterGrid(x0=1e5, y0=1e5, gsd_m=0.5, width=10, height=10)
    with pytest.raises(InputDataError, match="does not overlap"):
        reconstruct(cloud, no_ground(len(cloud)), tree_mask=np.zeros((10, 10), np.uint8), mask_grid=far)
    bad = tmp_path / "empty.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    assert main(["buildings", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "empty.ply" in err and "needs at least 10" in err
    assert not (tmp_path / "o" / "buildings.city.json").exists()


@pytest.mark.parametrize("extra", [["--lod", "1.3"], ["--lod", "1.3", "--ortho", "ORTHO"]])
def test_lod13_stepped_methods(town_buildings, tmp_path, extra):
    town, boxes, _ = town_buildings
    out = tmp_path / "b13"
    extra = [str(town / "ortho" / "ortho.tif") if a == "ORTHO" else a for a in extra]
    assert main(["buildings", str(town / "lidar" / "als.las"), "--out", str(out), "-q", *extra,
                 "--ground", str(boxes / "ground"),
                 "--tree-mask", str(town / "ortho" / "trees.png"),
                 "--tree-mask-grid", str(town / "ortho" / "ortho.json")]) == 0
    assert validate_cityjson(out / "buildings.city.json") == []
    doc = json.loads((out / "buildings.city.json").read_text())
    attrs = [o["attributes"] for o in doc["CityObjects"].values()]
    method = "lines" if "--ortho" in extra else "planes"
    assert all(a["method"] == method for a in attrs)
    crops = sorted((out / "crops").glob("*.tif")) if method == "lines" else []
    if method == "lines":                         # each building's orthophoto crop, georeferenced
        from gsrecon.core.io.rasters import read_raster

        assert len(crops) == len(attrs)
        img_r = read_raster(crops[0])
        img, grid = img_r.array, img_r.grid
        fp = json.loads((out / "footprints.geojson").read_text())["features"][0]["geometry"]["coordinates"][0]
        xmin, ymin, xmax, ymax = grid.bounds
        assert img.ndim == 3 and all(xmin <= x <= xmax and ymin <= y <= ymax for x, y in fp)
    else:
        assert not (out / "crops").exists()
    assert all(a["lod"] == "1.3" for a in attrs), [a["note"] for a in attrs]
    assert main(["evaluate", "buildings", "--pred", str(out), "--gt", str(town), "--out", str(tmp_path / "m.json")]) == 0
    assert main(["evaluate", "buildings", "--pred", str(boxes), "--gt", str(town), "--out", str(tmp_path / "mb.json")]) == 0
    m13 = json.loads((tmp_path / "m.json").read_text())
    mb = json.loads((tmp_path / "mb.json").read_text())
    # steps follow the roofs closer than one flat top per building
    assert m13["mean_height_rmse_m"] < mb["mean_height_rmse_m"]
    assert all(r["surface_rmse_m"] is not None for r in m13["buildings"])


def test_lod_and_method_must_agree(town_buildings, tmp_path, capsys):
    town, _, _ = town_buildings
    assert main(["buildings", str(town / "lidar" / "als.las"), "--out", str(tmp_path / "x"), "-q",
                 "--lod", "2.2", "--method", "planes"]) == 2
    assert "LoD1.3" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_geometry_metrics_against_itself_and_shifted():
    from gsrecon.core.io.cityjson import solid_to_trimesh
    from gsrecon.eval.buildings import geometry_metrics

    box = solid_to_trimesh(prism("b", shapely.box(0, 0, 10, 8), 0.0, 6.0))
    same = geometry_metrics(box, box)
    assert same["height_rmse_m"] < 1e-4 and same["surface_p95_m"] < 1e-3
    taller = solid_to_trimesh(prism("b", shapely.box(0, 0, 10, 8), 0.0, 7.0))
    m = geometry_metrics(taller, box)
    assert m["height_rmse_m"] == pytest.approx(1.0, abs=1e-3)
    # the taller box's faces: its roof 1 m off, the top metre of its walls up to 1 m off, the rest on
    assert 0.3 < m["surface_rmse_m"] < 1.0 and m["surface_p95_m"] == pytest.approx(1.0, abs=0.05)


def test_ground_result_of_another_cloud_is_refused(town_buildings, tmp_path, capsys):
    """``--ground`` must be the ground of the same points: another cloud's is a clear error, nothing written."""
    from gsrecon.core.io.clouds import read_las, write_las

    town, boxes, _ = town_buildings
    als = read_las(town / "lidar" / "als.las")
    fewer = tmp_path / "fewer.las"
    write_las(fewer, als.subset(np.arange(len(als)) % 2 == 0))
    assert main(["buildings", str(fewer), "--out", str(tmp_path / "x"), "--ground", str(boxes / "ground")]) == 2
    err = capsys.readouterr().err
    assert "another cloud" in err and "ground.las" in err
    assert not (tmp_path / "x" / "buildings.city.json").exists()
    assert main(["buildings", str(fewer), "--out", str(tmp_path / "y"), "--ground", str(tmp_path)]) == 2
    assert "not a ground result" in capsys.readouterr().err
