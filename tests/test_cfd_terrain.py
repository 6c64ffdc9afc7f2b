"""Urban wind on real ground and under real trees: the terrain as the mesh's ground, the buildings' bases
under it, the pedestrian-level cell sample, and the Lopes da Costa canopy (k-ε with the paper's eqs. 14-16)."""

import json

import numpy as np
import pytest
import trimesh

from gsrecon.cfd import foam
from gsrecon.cfd.case import CfdConfig, write_case
from gsrecon.cfd.geometry import Geometry, load_geometry
from gsrecon.cfd.run import read_sample, run_case
from gsrecon.cfd.terrain import (DtmSampler, TerrainGrid, blend, case_terrain, follow_terrain, read_points,
                                 sink_bases, write_points)
from gsrecon.core.errors import ConfigError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.rasters import Raster, read_geotiff, write_geotiff
from helpers import RUN_FOAM

needs_foam = pytest.mark.skipif(not RUN_FOAM,
                                reason=f"OpenFOAM is not installed ({foam.INSTALL}); in CI its absence fails")


def box(x0, y0, x1, y1, z0, z1) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=(x1 - x0, y1 - y0, z1 - z0))
    m.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
    return m


def _slope_dtm(path, bounds, ground_z, *, slope=0.06, bump_m=1.5, bump_at=(10.0, -15.0)) -> None:
    """A DTM of a slope along x and a Gaussian bump, 1 m pixels, over ``bounds`` (xmin, ymin, xmax, ymax)."""
    grid = RasterGrid.covering(*bounds, 1.0)
    X, Y = grid.centres()
    cx, cy = (bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2
    Z = ground_z + slope * (X - cx) + bump_m * np.exp(-((X - cx - bump_at[0]) ** 2 + (Y - cy - bump_at[1]) ** 2) / 200)
    write_geotiff(path, Z.astype(np.float32), grid, crs="EPSG:2056", nodata=float("nan"))


def test_the_terrain_is_the_dtm_inside_the_zone_and_flat_at_the_edges():
    grid = RasterGrid(-200.0, 200.0, 1.0, 400, 400)
    X, Y = grid.centres()
    Z = 10.0 + 0.05 * X + 0.02 * Y
    Z[:20, :20] = np.nan                                        # a gap: filled from its nearest pixels
    sample = DtmSampler(Raster(Z, grid, valid=np.isfinite(Z)))
    assert sample(np.array([0.5]), np.array([-0.5]))[0] == pytest.approx(10.0 + 0.05 * 0.5 - 0.02 * 0.5, abs=1e-9)
    assert np.isfinite(sample(np.array([-199.5]), np.array([199.5]))).all()
    assert sample.covers(np.array([0.0, 250.0]), np.array([0.0, 0.0])).tolist() == [True, False]
    R = np.array([[0.0, -1.0], [1.0, 0.0]])                     # a quarter turn: world -> case
    centre = np.array([5.0, -3.0, 10.0])
    t = case_terrain(sample, R, centre, x=(-120.0, 180.0), y=(-90.0, 90.0), n=(60, 36), inner_m=40.0, width_m=30.0)
    assert t.heights.shape == (37, 61)
    # inside the zone: the DTM minus the ground, at the world point of each case point
    xc, yc = np.array([10.0, -20.0, 0.0]), np.array([5.0, 15.0, 0.0])
    world = np.column_stack([xc, yc]) @ R + centre[:2]
    np.testing.assert_allclose(t.at(xc, yc), sample(world[:, 0], world[:, 1]) - 10.0, atol=1e-6)
    # at the domain's faces (70 m and more from the centre): flat, the inflow's ground
    edge = np.concatenate([t.heights[0], t.heights[-1], t.heights[:, 0], t.heights[:, -1]])
    assert np.abs(edge).max() < 1e-12
    assert blend(np.array([40.0, 55.0, 70.0]), 40.0, 30.0).tolist() == pytest.approx([1.0, 0.5, 0.0])


def test_building_bases_sink_below_the_ground_under_them():
    ground = lambda x, y: 0.1 * np.asarray(x)                   # noqa: E731 (rises with x)
    floating = box(0, 0, 10, 10, 0.6, 12)                       # its base 0.6 m above the flat ground
    buried = box(20, 0, 30, 10, -3.0, 8)                        # already deep: stays
    a, b = sink_bases([floating, buried], ground, 0.5)
    assert a.is_watertight and a.vertices[:, 2].min() == pytest.approx(0.0 - 0.5)
    assert a.vertices[:, 2].max() == pytest.approx(12.0)
    assert b.vertices[:, 2].min() == pytest.approx(-3.0)


def test_the_background_mesh_follows_the_terrain(tmp_path):
    header = "FoamFile\n{\n    version 2.0;\n    format ascii;\n    class vectorField;\n    object points;\n}\n\n"
    x, y, z = np.meshgrid(np.linspace(0, 40, 5), np.linspace(-20, 20, 5), np.linspace(0, 30, 4), indexing="ij")
    pts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    (tmp_path / "constant/polyMesh").mkdir(parents=True)
    write_points(tmp_path / "constant/polyMesh/points", header, pts)
    h = np.fromfunction(lambda j, i: 0.5 * i + 0.2 * j, (5, 5))
    TerrainGrid(0.0, -20.0, 10.0, 10.0, h).save(tmp_path / "terrain.npz")
    assert follow_terrain(tmp_path) > 0
    head, moved = read_points(tmp_path / "constant/polyMesh/points")
    assert head.startswith("FoamFile")
    expect = 0.5 * pts[:, 0] / 10 + 0.2 * (pts[:, 1] + 20) / 10
    np.testing.assert_allclose(moved[pts[:, 2] == 0, 2], expect[pts[:, 2] == 0], atol=1e-7)     # the ground on it
    np.testing.assert_allclose(moved[pts[:, 2] == 30, 2], 30.0, atol=1e-7)                   # the top flat
    np.testing.assert_allclose(moved[:, :2], pts[:, :2])
    (tmp_path / "constant/polyMesh/points").write_text("binary junk")
    with pytest.raises(Exception, match="not an ASCII OpenFOAM points file"):
        follow_terrain(tmp_path)


def test_canopy_and_terrain_settings_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="cfd.canopy must be one of"):
        CfdConfig(canopy="porous")
    with pytest.raises(ConfigError, match="terrain_blend_h"):
        CfdConfig(terrain_blend_h=6.0)
    g = Geometry(["a"], [box(0, 0, 10, 10, 0, 12)], ground_z=0.0,
                 trees=np.array([[20.0, -5.0, 2.5, 3.5, 8.5]]))
    info = write_case(tmp_path / "c", g, 270.0, CfdConfig(canopy="lopes-da-costa", leaf_area_density=2.0))
    assert info["trees"] == 1 and info["terrain"] is None
    assert "kEpsilonLopesdaCosta" in (tmp_path / "c/constant/turbulenceProperties").read_text()
    opts = (tmp_path / "c/constant/fvOptions").read_text()
    assert "powerLawLopesdaCosta" in opts and "betad" in opts and "topSurface" in opts
    # no leaves below the crown's base: 3.5 m of its 8.5 m
    assert "(0.4118 2)" in opts and "(0.4108 0)" in opts
    assert (tmp_path / "c/0/epsilon").is_file() and not (tmp_path / "c/0/omega").exists()
    disc = trimesh.load(tmp_path / "c/constant/triSurface/crown0001.stl")
    assert np.allclose(disc.vertices[:, 2], 8.5) and disc.area == pytest.approx(np.pi * 2.5 ** 2, rel=0.02)


@needs_foam
def test_a_case_on_sloping_terrain_meshes_and_samples_two_metres_above_it(tiny_town, tmp_path):
    g0 = load_geometry(tiny_town / "gt")
    v = np.concatenate([m.vertices for m in g0.meshes])
    lo, hi = v[:, :2].min(0) - 60, v[:, :2].max(0) + 60
    _slope_dtm(tmp_path / "dtm.tif", (*lo, *hi), g0.ground_z)
    geom = load_geometry(tiny_town / "gt", dtm=tmp_path / "dtm.tif")
    info = write_case(tmp_path / "case", geom, 270.0, CfdConfig(cell_m=8, iterations=150))
    assert info["terrain"]["relief_m"] > 3
    res = run_case(tmp_path / "case")
    assert "Mesh OK." in (tmp_path / "case/log.checkMesh").read_text()
    assert res.converged and min(v for v in res.residual_drop.values() if v is not None) >= 2
    sample = DtmSampler(read_geotiff(tmp_path / "dtm.tif"))
    # the monitoring points and the pedestrian-level cells: 2 m above the terrain (its bilinear form on
    # the 2.7 m background cells)
    p = np.asarray(info["probes_world"])
    assert np.abs(p[:, 2] - 2 - sample(p[:, 0], p[:, 1])).max() < 0.4
    s = read_sample(tmp_path / "case")
    assert len(s) == res.sample_points > len(p)
    assert np.abs(s[:, 2] - 2 - sample(s[:, 0], s[:, 1])).max() < 0.4
    assert np.median(np.abs(s[:, 2] - 2 - sample(s[:, 0], s[:, 1]))) < 0.05
    r = np.hypot(s[:, 0] - info["origin"][0], s[:, 1] - info["origin"][1])
    assert r.max() <= info["domain"]["radius_m"] + 1e-6
    assert 0 < np.median(s[:, 4]) < 1.5


@needs_foam
def test_the_lopes_da_costa_canopy_slows_the_wind_under_the_crowns(tiny_town, tmp_path):
    geom = load_geometry(tiny_town / "gt", trees=tiny_town / "gt" / "trees.json")
    speeds = {}
    for trees in (False, True):
        case = tmp_path / f"trees_{trees}"
        write_case(case, geom, 270.0, CfdConfig(cell_m=8, iterations=150, canopy="lopes-da-costa", trees=trees))
        res = run_case(case)
        assert res.converged
        s = read_sample(case)
        d = np.min(np.hypot(s[:, 0, None] - geom.trees[None, :, 0], s[:, 1, None] - geom.trees[None, :, 1])
                   - geom.trees[None, :, 2], axis=1)
        speeds[trees] = s[d < 0, 3]
    text = (tmp_path / "trees_True/log.simpleFoam").read_text()
    assert "kEpsilonLopesdaCosta" in text and text.count("powerLawLopesdaCosta") == len(geom.trees)
    assert len(speeds[True]) >= 5
    assert speeds[True].mean() < 0.95 * speeds[False].mean()
    info = json.loads((tmp_path / "trees_True/case.json").read_text())
    assert info["trees"] == len(geom.trees)


def test_buildings_from_a_mesh_file_one_per_body(tmp_path):
    from pyproj import CRS

    from gsrecon.core.crs import write_sidecar

    trimesh.util.concatenate([box(30, 0, 40, 10, 0, 8), box(0, 0, 10, 10, 0, 12)]).export(str(tmp_path / "b.stl"))
    write_sidecar(tmp_path / "b.stl", CRS.from_epsg(2056))
    g = load_geometry(tmp_path / "b.stl")
    assert g.ids == ["b0001", "b0002"] and g.tallest_m == pytest.approx(12.0)
    assert g.meshes[0].bounds[0, 0] == pytest.approx(0.0) and "2056" in g.crs_wkt
    info = write_case(tmp_path / "c", g, 270.0, CfdConfig())
    assert info["buildings"] == ["b0001", "b0002"]
    m = box(0, 0, 10, 10, 0, 12)
    trimesh.Trimesh(m.vertices, m.faces[:-2]).export(str(tmp_path / "open.stl"))      # a roof triangle short
    with pytest.raises(Exception, match=r"open.stl: building b0001 is not a closed solid"):
        load_geometry(tmp_path / "open.stl")
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    with pytest.raises(Exception, match="junk.obj"):
        load_geometry(tmp_path / "junk.obj")
