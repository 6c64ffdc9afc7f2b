"""Urban wind: the GCI on analytic sequences, the domain of the guidelines, the OpenFOAM dictionaries, bad
inputs, and OpenFOAM itself on the empty-domain homogeneity test and the tiny run's coarse case."""

import json
import math
import pathlib

import numpy as np
import pytest
import trimesh

from gsrecon.cfd import foam
from gsrecon.cfd.case import (CfdConfig, case_geometry, flow_rotation, graded_layers, log_law, plan_domain,
                              write_case, write_empty_case)
from gsrecon.cfd.geometry import Geometry, load_geometry, read_trees
from gsrecon.cfd.gci import gci, gci_table
from gsrecon.cfd.run import run_case
from gsrecon.cli import main
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.cityjson import BuildingSolid, write_cityjson
from gsrecon.core.io.rasters import write_geotiff
from helpers import RUN_FOAM

needs_foam = pytest.mark.skipif(not RUN_FOAM,
                                reason=f"OpenFOAM is not installed ({foam.INSTALL}); in CI its absence fails")


def test_gci_recovers_the_order_and_the_exact_value_of_an_analytic_sequence():
    r, p, f_exact, C = 1.3, 2.0, 4.0, 0.5
    h = np.array([1.0, r, r * r])                       # fine, base, coarse
    f = f_exact + C * h ** p
    g = gci(*f, r)
    assert g.convergence == "monotone"
    assert g.p == pytest.approx(p, rel=1e-9)
    assert g.extrapolated == pytest.approx(f_exact, rel=1e-9)
    # G_B / (r^p G_F) of an exact power law: e_BC / (r^p e_FB) = f_F / f_B (Roache's check, 1 as f_F -> f_B)
    assert g.asymptotic_ratio == pytest.approx(f[0] / f[1], rel=1e-9)
    e_fb = abs((f[1] - f[0]) / f[0])
    assert g.gci_fine_pct == pytest.approx(100 * 1.25 * e_fb / (r ** p - 1))      # eq. 17
    assert g.gci_coarse_pct == pytest.approx(r ** p * g.gci_base_pct)               # eq. 19
    # by hand: f = 4.5, 4.845, 5.42805; p = 2; G_F = 125 * (0.345 / 4.5) / 0.69
    assert g.gci_fine_pct == pytest.approx(125 * (0.345 / 4.5) / 0.69, rel=1e-9)


def test_gci_tells_oscillatory_and_converged_points():
    assert gci(1.0, 1.1, 1.05, 1.3).convergence == "oscillatory"
    assert math.isnan(gci(1.0, 1.1, 1.05, 1.3).p)
    d = gci(1.0, 1.2, 1.3, 1.3)                         # the change grows as the mesh is refined
    assert d.convergence == "divergent" and d.p < 0 and math.isnan(d.gci_fine_pct)
    c = gci(2.0, 2.0, 2.1, 1.3)
    assert c.convergence == "converged" and c.gci_fine_pct == 0
    with pytest.raises(InputDataError, match="r > 1"):
        gci(1, 2, 3, 1.0)
    t = gci_table({"u": [4.5, 1.0]}, {"u": [4.845, 1.1]}, {"u": [5.42805, 1.05]}, 1.3)["u"]["summary"]
    assert (t["n"], t["monotone"], t["oscillatory"]) == (2, 1, 1)


def box(x0, y0, x1, y1, z0, z1) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=(x1 - x0, y1 - y0, z1 - z0))
    m.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
    return m


def test_the_domain_follows_the_guidelines_and_grows_for_blockage():
    cfg = CfdConfig()
    b = box(-5, -5, 5, 5, 0, 10)
    d = plan_domain([b], cfg)
    H, R = 10.0, math.hypot(5, 5) + 5.0
    assert d.tallest_m == H and d.radius_m == pytest.approx(R)
    assert d.x == pytest.approx((-R - 5 * H, R + 15 * H))
    assert d.y == pytest.approx((-R - 5 * H, R + 5 * H))
    assert d.z_top == pytest.approx(6 * H)
    assert d.blockage == pytest.approx(100 / (2 * (R + 5 * H) * 6 * H))
    assert not d.enlarged
    wide = box(-5, -100, 5, 100, 0, 10)                 # a wall across the flow
    d = plan_domain([wide], cfg)
    assert d.enlarged and d.blockage <= cfg.max_blockage * 1.001


def test_wind_directions_rotate_the_flow_onto_plus_x():
    assert np.allclose(flow_rotation(270) @ [1, 0], [1, 0])          # a west wind blows east
    assert np.allclose(flow_rotation(0) @ [0, -1], [1, 0])           # a north wind blows south
    assert np.allclose(flow_rotation(45) @ [-1, -1] / math.sqrt(2), [1, 0])


def test_the_inflow_is_the_log_law_through_the_reference_speed():
    cfg = CfdConfig(u_ref_ms=5.0, z_ref_m=10.0, z0_m=0.1)
    assert log_law(10.0, cfg) == pytest.approx(5.0)
    n, grading = graded_layers(60.0, 1.0, 4.0)
    assert n > 60 / 4 and grading[0][2] == pytest.approx(1.2 ** (math.ceil(math.log(4) / math.log(1.2)) - 1))
    assert sum(g[0] for g in grading) == pytest.approx(1.0) and sum(g[1] for g in grading) == pytest.approx(1.0)


def test_dictionaries_are_openfoam_syntax(tmp_path):
    foam.write_dict(tmp_path / "d", {"a": 1.5, "b": (1, 0, 0), "c": {"type": "slip", "on": True},
                                     "#includeEtc": foam.Raw('"x.cfg"'), "div((nuEff*dev2(T(grad(U)))))": "x"})
    text = (tmp_path / "d").read_text()
    assert "FoamFile" in text and "a" in text and "1.5;" in text
    assert "(1 0 0);" in text and "type" in text and "true;" in text
    assert '#includeEtc "x.cfg"' in text
    assert "div((nuEff*dev2(T(grad(U))))) x;" in text


def _solid(bid: str, x0, y0, x1, y1, z0, z1, *, open_top=False) -> BuildingSolid:
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float)
    faces = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    sem = ["GroundSurface", "RoofSurface"] + ["WallSurface"] * 4
    if open_top:
        faces, sem = faces[:1] + faces[2:], sem[:1] + sem[2:]
    return BuildingSolid(bid, v, faces, sem)


def test_bad_geometry_is_a_clear_error(tmp_path):
    write_cityjson(tmp_path / "open.city.json", [_solid("b1", 0, 0, 10, 10, 0, 8, open_top=True)])
    with pytest.raises(InputDataError, match="building b1 is not a closed solid"):
        load_geometry(tmp_path / "open.city.json")
    write_cityjson(tmp_path / "ok.city.json", [_solid("b1", 0, 0, 10, 10, 0, 8), _solid("b2", 50, 0, 60, 10, 0, 8)])
    grid = RasterGrid(-5.0, 20.0, 1.0, 30, 30)                  # covers x -5..25: b2 lies outside
    write_geotiff(tmp_path / "dtm.tif", np.zeros((30, 30), np.float32), grid, crs=None)
    with pytest.raises(InputDataError, match="building b2 lies outside the terrain"):
        load_geometry(tmp_path / "ok.city.json", dtm=tmp_path / "dtm.tif")
    with pytest.raises(InputDataError, match="no such CityJSON"):
        load_geometry(tmp_path / "missing")
    with pytest.raises(ConfigError, match="cfd.cells"):
        CfdConfig(cells="medium")


def test_a_failed_mesh_check_is_a_clear_error(tmp_path):
    from gsrecon.cfd.run import checked_cells

    log = tmp_path / "log.checkMesh"
    log.write_text("Mesh stats\n    cells:            51685\n ***Max skewness = 4.91, 6 highly skew faces detected\n"
                   "\nFailed 1 mesh checks.\n")
    with pytest.raises(foam.OpenFoamError, match="checkMesh failed 1 check.*Max skewness = 4.91"):
        checked_cells(log)
    log.write_text("Mesh stats\n    cells:            9784\n\nMesh OK.\n")
    assert checked_cells(log) == 9784


def test_missing_openfoam_names_the_install_command(monkeypatch, tmp_path):
    monkeypatch.setattr(foam.shutil, "which", lambda name: None)
    with pytest.raises(InputDataError, match="apt-get install -y openfoam"):
        foam.run_program(tmp_path, "blockMesh")


@needs_foam
def test_the_empty_domain_keeps_its_inflow_profile(tmp_path, monkeypatch):
    """The guidelines' homogeneity test: the ABL over flat ground, no buildings, 300 m long."""
    monkeypatch.chdir(tmp_path)
    case = pathlib.Path("runs/empty")                   # a relative case folder, as `gsrecon run` gives
    info = write_empty_case(case, CfdConfig(iterations=300), length_m=300, width_m=60, height_m=60, scale_m=10)
    res = run_case(case)
    assert res.converged
    zs = info["heights_m"]
    inlet, outlet = res.speeds[:len(zs)], res.speeds[len(zs):]
    for z in (2.0, 10.0):
        i = zs.index(z)
        assert abs(outlet[i] / inlet[i] - 1) <= 0.05, (z, inlet[i], outlet[i])


@needs_foam
def test_the_tiny_runs_coarse_case_meshes_checks_converges_and_resumes(tiny_run, tiny_town, tmp_path, capsys):
    """The run's cfd step (its buildings over its DTM, the town's true crowns, cell 8 m, 150 iterations), then
    `gsrecon cfd` with the same inputs and config on a copy of it: resumed, nothing meshed again."""
    import shutil

    out = tmp_path / "cfd"
    shutil.copytree(tiny_run / "cfd", out)
    case = out / "wind_270"
    assert "Mesh OK." in (case / "log.checkMesh").read_text()
    res = json.loads((case / "results.json").read_text())
    s = res["summary"]
    assert s["cells"] <= 20_000 and s["iterations"] >= 50
    assert s["residual_drop_min_orders"] >= 2
    assert s["points"] >= 20 and 0 < s["ratio_median"] < 1.5
    rows = (case / "results.csv").read_text().splitlines()
    assert len(rows) == s["points"] + 1
    info = json.loads((case / "case.json").read_text())
    assert info["domain"]["blockage"] <= 0.03 + 1e-9
    assert info["trees"] > 0 and "cellZoneSet trees now size" in (case / "log.topoSet").read_text()
    assert "Porosity region canopy" in (case / "log.simpleFoam").read_text()
    t_mesh = (case / "log.snappyHexMesh").stat().st_mtime
    assert main(["cfd", str(tiny_run / "buildings"), "--dtm", str(tiny_run / "ground" / "dtm.tif"),
                 "--trees", str(tiny_town / "gt" / "trees.json"), "--out", str(out), "--iterations", "150",
                 "--set", "cell_m=8", "-q"]) == 0, capsys.readouterr().err
    assert (case / "log.snappyHexMesh").stat().st_mtime == t_mesh
    assert json.loads((case / "results.json").read_text())["summary"] == s
    # comfort under the shipped synthetic station year, and the speed-ratio raster
    assert main(["cfd-comfort", str(out), "--out", str(tmp_path / "comfort"), "-q"]) == 0
    c = json.loads((tmp_path / "comfort" / "comfort.json").read_text())
    assert c["records"] == 8760 and 0 < c["share_of_records_simulated"] < 1
    assert sum(c["categories"].values()) == c["points"] == s["points"]
    assert [r["direction_deg"] for r in c["climate"]] == [270.0]
    assert main(["cfd-grid", str(out), "--out", str(tmp_path / "grid"), "-q"]) == 0
    gj = json.loads((tmp_path / "grid" / "grid.json").read_text())["rasters"][0]
    assert gj["raster"] == "ratio_270.tif" and gj["loo"][gj["model"]]["rmse"] < 0.2
    from gsrecon.core.io.rasters import read_geotiff

    r = read_geotiff(tmp_path / "grid" / "ratio_270.tif")
    vals = np.asarray(r.array, float)
    # the cfd stage kriged the same raster itself (the default grid config), and lists it
    assert json.loads((out / "cfd.json").read_text())["rasters"][0]["raster"] == "ratio_270.tif"
    np.testing.assert_array_equal(read_geotiff(out / "ratio_270.tif").array, r.array)
    assert np.isfinite(vals).mean() > 0.3 and np.nanmax(vals) < 1.5
    from PIL import Image

    from gsrecon.cfd.pictures import CATEGORY_RGB, NODATA_RGB

    pic = np.asarray(Image.open(tmp_path / "grid" / "ratio_270.png").convert("RGB"))
    assert pic.shape[:2] == (4 * vals.shape[0], 4 * vals.shape[1])
    assert (pic[::4, ::4][~np.isfinite(vals)] == NODATA_RGB).all()             # off the zone and in buildings
    cp = np.asarray(Image.open(tmp_path / "comfort" / "comfort.png").convert("RGB")).reshape(-1, 3)
    for cat in c["categories"]:                                               # every category drawn
        assert (cp == CATEGORY_RGB[cat]).all(1).any(), cat
    # over the town's orthophoto: its pixels under the points' discs, the same categories drawn
    assert main(["cfd-comfort", str(out), "--out", str(tmp_path / "comfort_ortho"), "--ortho",
                 str(tiny_town / "ortho" / "ortho.tif"), "-q"]) == 0
    co = np.asarray(Image.open(tmp_path / "comfort_ortho" / "comfort.png").convert("RGB"))
    def white_middle(a):                               # the white share of the picture's middle third
        h, w = a.shape[:2]
        return (a[h // 3:2 * h // 3, w // 3:2 * w // 3].reshape(-1, 3) == 255).all(1).mean()

    plain = np.asarray(Image.open(tmp_path / "comfort" / "comfort.png").convert("RGB"))
    assert co.shape == plain.shape and white_middle(plain) > 0.1 and white_middle(co) == 0   # the ortho fills it
    from gsrecon.cfd.pictures import sample_rgb
    from gsrecon.core.io.rasters import read_raster

    ortho = read_raster(tiny_town / "ortho" / "ortho.tif")
    g = ortho.grid
    one = RasterGrid(g.x0, g.y0, g.gsd_m * 4, g.width // 4, g.height // 4)
    np.testing.assert_array_equal(sample_rgb(ortho, one, 4)[:, :, :], ortho.array[:4 * one.height, :4 * one.width, :3])
    for cat in c["categories"]:
        assert (co.reshape(-1, 3) == CATEGORY_RGB[cat]).all(1).any(), cat


@needs_foam
def test_a_mesher_failure_is_a_clear_error(tiny_town, tmp_path, capsys):
    geom = load_geometry(tiny_town / "gt")
    case = tmp_path / "bad"
    write_case(case, geom, 270.0, CfdConfig(cell_m=8, iterations=10))
    text = (case / "system/snappyHexMeshDict").read_text()
    (case / "system/snappyHexMeshDict").write_text(text.replace("castellatedMeshControls", "castellatedMeshControlz"))
    with pytest.raises(foam.OpenFoamError, match="snappyHexMesh failed on"):
        run_case(case)
    assert main(["cfd", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert "no such CityJSON" in capsys.readouterr().err


def test_case_geometry_moves_the_buildings_to_the_origin():
    g = Geometry(["a"], [box(100, 200, 110, 210, 5, 15)], ground_z=5.0)
    meshes, R, centre = case_geometry(g, 0.0)
    v = meshes[0].vertices
    assert np.allclose(centre, [105, 205, 5])
    assert v[:, 2].min() == pytest.approx(0) and np.allclose(v[:, :2].mean(0), 0, atol=1e-9)


def test_weibull_fit_recovers_known_shape_and_scale():
    from gsrecon.cfd.comfort import fit_weibull

    rng = np.random.default_rng(0)
    for k, c in ((2.0, 4.5), (1.4, 3.0)):
        v = c * rng.weibull(k, 20_000)
        w = fit_weibull(v, location="zero")
        assert abs(w.k / k - 1) < 0.03 and abs(w.c / c - 1) < 0.03, (k, c, w)
        w3 = fit_weibull(v)                                   # location fitted (eq. 20): near zero here
        assert abs(w3.c / c - 1) < 0.05 and w3.mu < 0.1 * c


def test_a_point_of_known_exceedance_gets_its_category():
    from gsrecon.cfd.comfort import ComfortConfig, Weibull, categories, exceedance

    # one direction, A = 1, k = 2, c = 4 m/s, mu = 0; a point at ratio 0.5: P(V_ped > v) = exp(-(v / 2)^2)
    climate = {270.0: (1.0, Weibull(2.0, 4.0, 0.0))}
    ratios = {270.0: np.array([0.5, 1.5])}
    p = exceedance(ratios, climate, 3.6)
    assert p[0] == pytest.approx(math.exp(-(1.8 ** 2)))
    cats = categories(ratios, climate, ComfortConfig(records="hourly"))
    # by hand, point 0: 8760 exp(-(1.8)^2) = 342.6 > 52 times at 3.6 m/s: not I; 8760 exp(-(2.7)^2) = 5.9
    # <= 52 at 5.4, 8760 exp(-(3.8)^2) = 0.0047 <= 12 at 7.6, and ~0 at 15.2: category II
    assert cats["category"][0] == "II"
    # point 1 (ratio 1.5, V_station = V / 1.5): 8760 exp(-(12.5/6)^2) = 113 > 12 at 12.5 m/s: category V
    assert cats["category"][1] == "V"
    nen = categories(ratios, climate, ComfortConfig(criteria="nen8100"))
    # P(V > 5) at point 0 = exp(-(2.5)^2) = 0.19 %: class A; at point 1 = exp(-(5/6)^2) = 50 %: class E
    assert list(nen["category"]) == ["A", "E"]
    # Lawson LDDC at ratios 0.5, 1.0, 1.5 (P(V_ped > v) = exp(-(v / 2)^2), exp(-(v / 4)^2), exp(-(v / 6)^2)):
    # P(> 4) = 1.8 % <= 5 %: A (sitting); P(> 6) = 10.5 % but P(> 8) = 1.8 %: C (strolling); P(> 10) = 6.2 %:
    # E. Safety: P(> 15) = exp(-6.25) = 0.19 % > 0.022 % at ratio 1.5, P(> 20) = 0.0015 % is not
    law = categories({270.0: np.array([0.5, 1.0, 1.5])}, climate, ComfortConfig(criteria="lawson"))
    assert list(law["category"]) == ["A", "C", "E"]
    assert list(law["safety"]) == ["safe", "safe", "unsafe for frail pedestrians and cyclists"]
    assert law["p_10"][2] == pytest.approx(math.exp(-(10 / 6) ** 2))


def test_station_files_are_checked(tmp_path):
    from gsrecon.cfd.comfort import read_station

    (tmp_path / "s.csv").write_text("direction,speed_ms\n270,4\n")
    with pytest.raises(InputDataError, match="missing column.*direction_deg"):
        read_station(tmp_path / "s.csv")
    (tmp_path / "t.csv").write_text("direction_deg,speed_ms\n270,fast\n")
    with pytest.raises(InputDataError, match="line 2"):
        read_station(tmp_path / "t.csv")


def test_tree_crowns_become_a_drag_zone(tmp_path):
    (tmp_path / "trees.json").write_text(json.dumps({"trees": [
        {"id": "t1", "crown_center": [20.0, -5.0, 6.0], "crown_radii_m": [3.0, 2.0, 2.5]}]}))
    crowns = read_trees(tmp_path / "trees.json")
    assert crowns.tolist() == [[20.0, -5.0, 2.5, 3.5, 8.5]]
    g = Geometry(["a"], [box(0, 0, 10, 10, 0, 12)], ground_z=0.0, trees=crowns)
    info = write_case(tmp_path / "c", g, 270.0, CfdConfig(tree_drag_cd=0.25, leaf_area_density=2.0))
    assert info["trees"] == 1
    topo = (tmp_path / "c/system/topoSetDict").read_text()
    assert "cylinderToCell" in topo and "radius 2.500" in topo and "setToCellZone" in topo
    assert "(1 1 1)" in (tmp_path / "c/constant/fvOptions").read_text()             # f = 2 C_d a = 1
    off = write_case(tmp_path / "d", g, 270.0, CfdConfig(trees=False))
    assert off["trees"] == 0 and not (tmp_path / "d/system/topoSetDict").exists()
    (tmp_path / "bad.json").write_text(json.dumps({"trees": [{"id": "t9", "crown_center": [1, 2]}]}))
    with pytest.raises(InputDataError, match="tree t9 needs crown_center"):
        read_trees(tmp_path / "bad.json")


def test_every_direction_samples_the_same_world_points(tmp_path):
    g = Geometry(["a", "b"], [box(0, 0, 10, 10, 0, 12), box(30, 5, 40, 20, 0, 8)], ground_z=0.0)
    cfg = CfdConfig(monitor_spacing_m=4.0)
    a = write_case(tmp_path / "w270", g, 270.0, cfg)
    b = write_case(tmp_path / "w0", g, 0.0, cfg)
    assert len(a["probes_world"]) > 20
    assert np.allclose(a["probes_world"], b["probes_world"])
    R = np.asarray(b["rotation"])
    local = np.asarray(b["probes_case"])[:, :2]
    assert np.allclose(local @ R, np.asarray(b["probes_world"])[:, :2] - np.asarray(b["origin"])[:2])


def test_kriging_a_smooth_field_beats_nothing_and_keeps_off_the_buildings():
    from gsrecon.cfd.grid import GridConfig, wind_grid

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 100, (60, 2))
    field = lambda x, y: 0.5 + 0.004 * x + 0.002 * y + 0.05 * np.sin(x / 20)  # noqa: E731
    v = field(xy[:, 0], xy[:, 1])
    g = wind_grid(xy, v, GridConfig(gsd_m=5.0, models=("linear", "gaussian", "spherical")),
                  valid=lambda x, y: ~((x > 40) & (x < 60) & (y > 40) & (y < 60)))
    assert g.model in ("linear", "gaussian", "spherical")
    assert g.loo[g.model]["rmse"] <= min(g.loo[m]["rmse"] for m in ("linear", "gaussian", "spherical"))
    assert g.loo[g.model]["rmse"] < 0.1 * v.std()                 # far better than the mean
    assert g.loo["linear_interpolation"]["n"] < 60                 # hull points have no linear prediction
    X, Y = g.grid.centres()
    inner = (X > 10) & (X < 90) & (Y > 10) & (Y < 90) & np.isfinite(g.values)
    assert np.abs(g.values[inner] - field(X[inner], Y[inner])).max() < 0.02
    hole = (X > 40) & (X < 60) & (Y > 40) & (Y < 60)
    assert np.isnan(g.values[hole]).all()
    with pytest.raises(InputDataError, match="at least 10"):
        wind_grid(xy[:5], v[:5])


def test_crowns_from_the_true_mask_match_the_true_trees(tiny_run):
    """The tiny town's true tree mask with its true DSM over the ground step's DTM gives its four crowns: the
    discs overlap the true ones (IoU > 0.9) and the tops are within 0.5 m; a patch on flat ground is no tree."""
    import dataclasses

    import shapely

    from gsrecon.cfd.geometry import crowns_from_mask, read_trees, write_trees
    from gsrecon.core.io.rasters import read_raster

    town = tiny_run / "synth"
    mask = read_raster(town / "ortho" / "trees.png", sidecar=town / "ortho" / "ortho.json")
    dsm, dtm = read_raster(town / "ortho" / "dsm.tif"), read_raster(tiny_run / "ground" / "dtm.tif")
    crowns = crowns_from_mask(mask, dsm, dtm)
    truth = read_trees(town / "gt" / "trees.json")
    assert len(crowns) == len(truth) == 4

    def discs(a):
        return shapely.union_all([shapely.Point(x, y).buffer(r) for x, y, r, _, _ in a])

    a, b = discs(crowns), discs(truth)
    assert a.intersection(b).area / a.union(b).area > 0.9
    order = [int(np.argmin(np.hypot(*(truth[:, :2] - c[:2]).T))) for c in crowns]
    assert np.abs(crowns[:, 4] - truth[order, 4]).max() < 0.5
    assert (crowns[:, 3] < crowns[:, 4]).all()
    write_trees(tiny_run.parent / "crowns.json", crowns)
    np.testing.assert_allclose(read_trees(tiny_run.parent / "crowns.json"), crowns, atol=1e-9)
    flat = dataclasses.replace(dsm, array=np.zeros_like(dsm.array))
    assert len(crowns_from_mask(mask, flat, dataclasses.replace(flat))) == 0      # no height: no tree
    g = read_raster(tiny_run / "ground" / "dsm.tif").array
    z = read_raster(tiny_run / "ground" / "dtm.tif").array
    both = np.isfinite(g) & np.isfinite(z)
    assert both.mean() > 0.9 and (g[both] >= z[both] - 0.5).mean() > 0.99     # the lidar's surface over its DTM


def test_local_kriging_with_every_point_is_pykriges_kriging():
    """The fast path of large cases (the variogram fitted once, each value from its nearest points) with all
    the points as neighbours gives pykrige's ordinary kriging: values and variances to 1e-9. (The gaussian
    model's system is ill-conditioned: the two solvers differ there by up to 0.04, so it is not compared.)
    Beyond LOCAL_FROM points the raster comes from the neighbours and stays close to a smooth truth."""
    from gsrecon.cfd.grid import LOCAL_FROM, GridConfig, _krige, local_kriging, wind_grid

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (150, 2))
    v = np.sin(xy[:, 0] / 20) + np.cos(xy[:, 1] / 15) + rng.normal(0, 0.05, 150)
    targets = rng.uniform(0, 100, (300, 2))
    for model in ("linear", "power", "spherical", "exponential"):
        ok = _krige(xy, v, model, 6)
        z, s2 = ok.execute("points", targets[:, 0], targets[:, 1])
        zl, sl = local_kriging(ok, xy, v, targets, k=len(v))
        np.testing.assert_allclose(zl, np.asarray(z), atol=1e-9)
        np.testing.assert_allclose(sl, np.asarray(s2), atol=1e-9)
    n = LOCAL_FROM + 200
    xy = rng.uniform(0, 200, (n, 2))
    truth = lambda x, y: 0.5 + 0.3 * np.sin(x / 40) * np.cos(y / 50)        # noqa: E731
    g = wind_grid(xy, truth(xy[:, 0], xy[:, 1]), GridConfig(gsd_m=5.0, models=("spherical",)))
    X, Y = g.grid.centres()
    inner = (X > 20) & (X < 180) & (Y > 20) & (Y < 180)
    assert np.nanmax(np.abs(g.values[inner] - truth(X[inner], Y[inner]))) < 0.02
    assert g.loo["spherical"]["rmse"] < 0.01


def test_local_leave_one_out_of_linear_interpolation_is_the_exact_one(monkeypatch):
    """Beyond LOCAL_FROM points each point's linear leave-one-out comes from its nearest others only: where
    both give a value it is the exact one (re-triangulating all the others) at 98 % of the points, and it
    gives one at all but a few hull points more."""
    import gsrecon.cfd.grid as grid

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 100, (300, 2))
    v = np.sin(xy[:, 0] / 20) + np.cos(xy[:, 1] / 15)
    monkeypatch.setattr(grid, "LOCAL_FROM", 10 ** 9)
    exact = grid.loo_linear(xy, v)
    monkeypatch.setattr(grid, "LOCAL_FROM", 0)
    local = grid.loo_linear(xy, v)
    both = np.isfinite(exact) & np.isfinite(local)
    assert (np.abs(exact[both] - local[both]) < 1e-9).mean() > 0.98
    assert np.isfinite(local).sum() >= np.isfinite(exact).sum() - 0.03 * len(v)


def test_unsteadiness_is_the_spread_of_the_last_iterations():
    from gsrecon.cfd.run import unsteadiness

    it = np.arange(1000)[:, None]
    series = np.concatenate([np.full((1000, 1), 2.0),                              # steady
                             2.0 + 0.1 * np.sin(2 * np.pi * it / 25),              # oscillating wake
                             np.where(it < 500, 5.0, 3.0)], axis=1)                # settled before the tail
    u = unsteadiness(series)
    assert u["iterations"] == 200
    assert u["max_ms"] == pytest.approx(0.1 / math.sqrt(2), rel=1e-3)
    assert u["median_ms"] == pytest.approx(0.0, abs=1e-12)
