"""The synthetic town: outputs, conventions and ground truth, on the ``tiny`` preset."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gsrecon.core.config import ConfigError
from gsrecon.core.frames import RasterGrid, camera_center, project
from gsrecon.core.io.cityjson import read_cityjson, validate_cityjson
from gsrecon.core.io.clouds import read_las, read_ply
from gsrecon.core.io.rasters import read_geotiff, read_image
from gsrecon.synth import preset
from gsrecon.synth.scene import ROOF, WALL, build_scene
from gsrecon.synth.render import Renderer

LAYOUT = ["cameras.json", "gcp_list.txt", "gt/gcps.json", "scene.json", "ortho/ortho.tif", "ortho/ortho.json", "ortho/trees.png", "ortho/dsm.tif",
          "lidar/als.las", "lidar/tls.ply", "gt/buildings.city.json", "gt/planes.json", "gt/terrain.ply",
          "gt/trees.json", "gt/surface.ply", "gt/surface_all.ply"]


def test_layout(tiny_town):
    for rel in LAYOUT:
        assert (tiny_town / rel).is_file(), rel
    cams = json.loads((tiny_town / "cameras.json").read_text())
    names = sorted(p.name for p in (tiny_town / "images").glob("*.jpg"))
    assert names == sorted(im["name"] for im in cams["images"])
    img = read_image(tiny_town / "images" / names[0])
    assert img.shape == (cams["height"], cams["width"], 3)
    assert not list(tiny_town.rglob(".*.tmp*")), "temporary files left behind"


def test_ground_truth_buildings_are_valid_watertight_solids(tiny_town):
    assert validate_cityjson(tiny_town / "gt/buildings.city.json") == []
    buildings = read_cityjson(tiny_town / "gt/buildings.city.json")
    assert len(buildings) == 4
    for b in buildings:
        assert set(b.semantics) == {"RoofSurface", "WallSurface", "GroundSurface"}
        assert b.attributes["roofType"] in ("flat", "gable", "hip", "shed", "pyramid", "mansard", "stepped")


def test_planes_json_format(tiny_town):
    planes = json.loads((tiny_town / "gt/planes.json").read_text())["planes"]
    ids = {b.id for b in read_cityjson(tiny_town / "gt/buildings.city.json")}
    assert planes and {p["building_id"] for p in planes} == ids
    for p in planes:
        n = np.asarray(p["normal"])
        poly = np.asarray(p["polygon"])
        assert abs(np.linalg.norm(n) - 1) < 1e-9 and n[2] > 0
        assert len(poly) >= 3 and not np.allclose(poly[0], poly[-1])
        assert np.abs(poly @ n + p["d"]).max() < 2e-6
        # area_m2 is the true (sloped) area: the shoelace area in the plane
        area = 0.5 * np.linalg.norm(np.cross(poly, np.roll(poly, -1, axis=0)).sum(axis=0))
        holes = sum(0.5 * np.linalg.norm(np.cross(np.asarray(h), np.roll(np.asarray(h), -1, axis=0)).sum(axis=0))
                    for h in p["holes"])
        assert p["area_m2"] == pytest.approx(area - holes, rel=1e-6, abs=1e-4)


def test_orthophoto_dsm_and_georeferencing(tiny_town):
    meta = json.loads((tiny_town / "ortho/ortho.json").read_text())
    grid = RasterGrid.from_json(meta)
    ortho_r = read_geotiff(tiny_town / "ortho/ortho.tif")
    ortho, g_tif = ortho_r.array, ortho_r.grid
    dsm_r = read_geotiff(tiny_town / "ortho/dsm.tif")
    dsm, g_dsm = dsm_r.array, dsm_r.grid
    assert g_tif == grid == g_dsm and ortho.shape == (grid.height, grid.width, 3)
    # the DSM at the centre of every large roof plane equals the plane's height there
    planes = json.loads((tiny_town / "gt/planes.json").read_text())["planes"]
    trees = json.loads((tiny_town / "gt/trees.json").read_text())["trees"]
    crowns = np.array([t["crown_center"][:2] for t in trees]).reshape(-1, 2)
    radii = np.array([max(t["crown_radii_m"]) for t in trees])
    errors = []
    for p in planes:
        if p["part"] != "roof" or p["area_m2"] < 15:
            continue
        poly = np.asarray(p["polygon"])
        c = poly[:, :2].mean(axis=0) * 0.7 + poly[0, :2] * 0.3  # inside a convex-ish face
        import shapely

        if not shapely.Polygon(poly[:, :2]).contains(shapely.Point(*c)):
            continue
        if len(crowns) and (np.linalg.norm(crowns - c, axis=1) < radii + 0.5).any():
            continue  # a crown hangs over it
        n, d = np.asarray(p["normal"]), p["d"]
        z_plane = -(d + n[0] * c[0] + n[1] * c[1]) / n[2]
        col, row, inside = grid.world_to_index(c[0], c[1])
        assert inside
        errors.append(abs(float(dsm[row, col]) - z_plane))
    assert len(errors) >= 4
    # a DSM pixel is the height at the pixel centre: within gsd/2 * slope of the point
    assert np.median(errors) < 0.1 and max(errors) < 0.6


def test_tree_mask_marks_crowns_not_roofs(tiny_town):
    mask = read_image(tiny_town / "ortho/trees.png", grayscale=True)
    assert set(np.unique(mask)) <= {0, 255}
    grid = RasterGrid.from_json(json.loads((tiny_town / "ortho/ortho.json").read_text()))
    trees = json.loads((tiny_town / "gt/trees.json").read_text())["trees"]
    assert trees
    for t in trees:
        col, row, inside = grid.world_to_index(*t["crown_center"][:2])
        if inside:
            assert mask[row, col] == 255, t["id"]
    assert 0.005 < (mask > 0).mean() < 0.5


def test_als_classes_and_accuracy(tiny_town, tiny_scene):
    als = read_las(tiny_town / "lidar/als.las")
    cls = als.fields["classification"]
    assert set(np.unique(cls)) <= {1, 2, 3, 4, 5, 6, 7, 18}
    assert {2, 6, 5} <= set(np.unique(cls))
    g = cls == 2
    dz = als.xyz[g, 2] - tiny_scene.terrain.z(als.xyz[g, :2])
    assert abs(np.median(dz)) < 0.01 and np.percentile(np.abs(dz), 99) < 0.15  # 3 cm range noise
    assert (als.fields["number_of_returns"] == 2).any(), "no pulse went through a crown"
    # density close to the requested one
    xmin, ymin, xmax, ymax = tiny_scene.bounds
    density = (cls != 7).sum() / ((xmax - xmin) * (ymax - ymin))
    assert density == pytest.approx(tiny_scene.cfg.als_density_per_m2, rel=0.25)


def test_tls_sees_facades_not_roofs(tiny_town):
    tls = read_ply(tiny_town / "lidar/tls.ply")
    surf = read_ply(tiny_town / "gt/surface_all.ply")
    tree = cKDTree(surf.xyz)
    _, idx = tree.query(tls.xyz[:: max(1, len(tls) // 50000)])
    sem = surf.fields["semantic"][idx]
    on_building = np.isin(sem, [ROOF, WALL])
    assert on_building.sum() > 1000
    wall_share = (sem == WALL).sum() / on_building.sum()
    assert wall_share > 0.9


def test_surface_samples_are_seen_by_two_cameras(tiny_town):
    seen = read_ply(tiny_town / "gt/surface.ply")
    allp = read_ply(tiny_town / "gt/surface_all.ply")
    assert (seen.fields["n_views"] >= 2).all()
    assert 0.3 < len(seen) / len(allp) < 1.0  # walls under crowns, backs of things: not seen
    # spot check visibility: a sample counted as seen by >= 2 is in front of >= 2 cameras
    cams = json.loads((tiny_town / "cameras.json").read_text())
    K = np.asarray(cams["K"])
    pts = seen.xyz[:: max(1, len(seen) // 200)]
    in_view = np.zeros(len(pts), int)
    for im in cams["images"]:
        uv, z = project(pts, im["viewmat"], K)
        in_view += (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cams["width"]) & (uv[:, 1] >= 0) & (uv[:, 1] < cams["height"])
    assert (in_view >= 2).all()


def test_cameras_json_conventions(tiny_town):
    cams = json.loads((tiny_town / "cameras.json").read_text())
    kinds = {im["kind"] for im in cams["images"]}
    assert kinds == {"nadir", "oblique"}
    for im in cams["images"]:
        vm = np.asarray(im["viewmat"])
        np.testing.assert_allclose(camera_center(vm), im["center"], atol=1e-9)
        R = vm[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        gps_err = np.asarray(im["gps"]) - np.asarray(im["center"])
        assert np.abs(gps_err).max() < 6 * max(cams["gps_sigma_m"])
    nadir = [im for im in cams["images"] if im["kind"] == "nadir"]
    # nadir cameras look straight down (+z camera axis = world -z)
    for im in nadir:
        np.testing.assert_allclose(np.asarray(im["viewmat"])[2, :3], [0, 0, -1], atol=1e-12)


def test_control_points_are_surveyed_targets_marked_where_cameras_see_them(tiny_town):
    """gcp_list.txt: targets on open ground spread over the flight, each marked in the images that
    see it at its projection (0.5 px click noise), its surveyed position within the survey noise."""
    from gsrecon.core.io.gcps import read_gcp_list

    crs, points = read_gcp_list(tiny_town / "gcp_list.txt")
    truth = {g["name"]: g for g in json.loads((tiny_town / "gt/gcps.json").read_text())["gcps"]}
    cams = {im["name"]: im for im in json.loads((tiny_town / "cameras.json").read_text())["images"]}
    K = np.asarray(json.loads((tiny_town / "cameras.json").read_text())["K"])
    assert "local" in crs and len(points) == 5 and set(points) == set(truth)
    xy = np.array([truth[n]["xyz"][:2] for n in points])
    assert np.ptp(xy[:, 0]) > 20 and np.ptp(xy[:, 1]) > 20            # spread, not in a line
    for name, cp in points.items():
        true = np.asarray(truth[name]["xyz"])
        assert np.abs(cp.xyz - true).max() < 0.2                       # 2 / 3 cm survey noise
        assert len(cp.observations) == truth[name]["views"] >= 3
        for image, u, v in cp.observations:
            uv, z = project(true[None], np.asarray(cams[image]["viewmat"]), K)
            assert z[0] > 0 and np.linalg.norm(uv[0] - [u, v]) < 3.0      # 6 sigma of the click noise


def test_forward_overlap_of_consecutive_nadirs(tiny_town):
    cams = json.loads((tiny_town / "cameras.json").read_text())
    cfg = preset("tiny")
    nadir = [im for im in cams["images"] if im["kind"] == "nadir"]
    c = np.array([im["center"] for im in nadir])
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    along = step[step < 0.5 * cfg.altitude_m]  # exclude jumps between lines
    foot_h = cfg.altitude_m * cfg.image_height_px / cfg.focal_px
    overlap = 1 - along / foot_h
    assert (overlap >= 0.75 - 1e-6).all() and (overlap <= 0.85 + 1e-6).all()


def test_rendered_pixel_matches_scene_colour(tiny_scene):
    """A camera pixel and the orthophoto pixel of the same ground point have the same colour."""
    r = Renderer(tiny_scene)
    grid = RasterGrid.covering(-2, -2, 2, 2, 0.05)
    ortho, dsm, sem = r.render_ortho(grid, 100.0)
    from gsrecon.core.frames import intrinsics, look_at

    K = intrinsics(400, 400, 40, 40)
    vm = look_at([0, 0, 30 + tiny_scene.terrain.z(np.zeros((1, 2)))[0]], [0, 0, -100], up=[0, 1, 0])
    img = r.render_image(vm, K, 80, 80, 1)
    # centre pixel of the camera sees the point (0, 0): compare to the ortho pixel there
    col, row, _ = grid.world_to_index(0.0, 0.0)
    assert np.abs(img[40, 40].astype(int) - ortho[row, col].astype(int)).max() <= 12


def test_deterministic_for_a_seed_and_different_across_seeds():
    a = build_scene(preset("tiny", seed=5))
    b = build_scene(preset("tiny", seed=5))
    c = build_scene(preset("tiny", seed=6))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.tri_semantic, b.tri_semantic)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_demo_preset_has_every_roof_type_and_footprint():
    s = build_scene(preset("demo", seed=0))
    roofs = {b.spec.roof_type for b in s.buildings}
    assert roofs == {"flat", "gable", "hip", "shed", "pyramid", "mansard", "stepped"}
    assert {b.spec.footprint for b in s.buildings} == {"rect", "L", "T", "U"}
    assert any(b.spec.roof_material == "green" for b in s.buildings)
    assert any(t.overhangs for t in s.trees)
    assert any(k == "chimney" for b in s.buildings for k in (p.kind for p in b.spec.parts))
    assert {sh.kind for sh in s.shrubs} == {"shrub", "hedge"}      # low vegetation for the ground stage


@pytest.mark.parametrize("bad", [dict(ortho_gsd_m=0.0), dict(lots_x=0), dict(forward_overlap=1.2),
                                 dict(lot_size_m=8.0), dict(park_lots=4), dict(hedge_height_m=(2.0, 1.0)),
                                 dict(shrubs_per_lot=-1.0)])
def test_bad_config_is_a_clear_error(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        preset("tiny", **bad)


def test_unknown_preset():
    with pytest.raises(ConfigError, match="unknown synth preset 'huge'; choose from tiny, demo, large"):
        preset("huge")


def test_output_path_that_is_a_file(tmp_path):
    from gsrecon.core.errors import InputDataError
    from gsrecon.synth import synthesize

    f = tmp_path / "taken"
    f.write_text("x")
    with pytest.raises(InputDataError, match="taken: output path exists and is not a folder"):
        synthesize(preset("tiny"), f)


def test_large_preset_scene_and_flight():
    from gsrecon.synth.sensors import flight_plan

    s = build_scene(preset("large", seed=1))
    assert len(s.buildings) == 36 - 3
    poses = flight_plan(s)
    assert 80 < len(poses) < 400


def test_photographs_rendered_in_workers_are_the_ones_rendered_here(tmp_path):
    """Photographs come out of spawned workers (each building the town from the config) byte for byte as
    out of this process; the workers run under GSRECON_NUM_THREADS."""
    from gsrecon.core.parallel import ParallelConfig, map_ordered
    from gsrecon.synth import generate

    from gsrecon.synth import render, sensors, truth

    cfg = preset("tiny", seed=2)
    picks = [0, 7, 13]
    seen = {}
    for sub, workers in (("here", 1), ("workers", 2)):
        tasks = [(cfg, i, str(tmp_path / sub / f"{i}.jpg")) for i in picks]
        seen[sub] = map_ordered(generate._photo, tasks, ParallelConfig(workers=workers, chunk=1))
    generate._TOWN.clear()
    for i in picks:
        here, there = (tmp_path / "here" / f"{i}.jpg").read_bytes(), (tmp_path / "workers" / f"{i}.jpg").read_bytes()
        assert here == there, i
    assert len({(tmp_path / "here" / f"{i}.jpg").read_bytes() for i in picks}) == 3
    # each photograph's task also says which ground-truth samples its camera sees: count_views' answer
    sc = build_scene(cfg)
    r = render.Renderer(sc)
    pts, _, nrm = truth.surface_samples(sc, r)
    poses, K = sensors.flight_plan(sc), sensors.camera_matrix(sc)
    for k, i in enumerate(picks):
        ref = np.zeros(len(pts), dtype=bool)
        ref[truth.visible_in(r, pts, nrm, poses[i], K, cfg.image_width_px, cfg.image_height_px)[0]] = True
        for sub in seen:
            assert np.array_equal(np.unpackbits(seen[sub][k], count=len(pts)).astype(bool), ref), (sub, i)
        assert 0 < ref.sum() < len(pts)
    views = truth.count_views(r, pts, nrm, [poses[i] for i in picks], K, cfg.image_width_px, cfg.image_height_px)
    assert np.array_equal(views, sum(np.unpackbits(b, count=len(pts)).astype(np.uint16) for b in seen["here"]))
    # a process that answered for one town answers for the next one from that town's own samples
    other = preset("tiny", seed=3)
    generate._photo((cfg, 0, str(tmp_path / "first.jpg")))
    bits = generate._photo((other, 0, str(tmp_path / "other.jpg")))
    generate._TOWN.clear()
    so = build_scene(other)
    ro = render.Renderer(so)
    po, _, no = truth.surface_samples(so, ro)
    ref = np.zeros(len(po), dtype=bool)
    ref[truth.visible_in(ro, po, no, sensors.flight_plan(so)[0], sensors.camera_matrix(so), other.image_width_px,
                         other.image_height_px)[0]] = True
    assert len(po) != len(pts) and np.array_equal(np.unpackbits(bits, count=len(po)).astype(bool), ref)


def test_shrubs_and_hedges_stand_on_the_lawns_and_leave_the_rest_of_the_town_as_it_was():
    """Low vegetation draws from streams of its own: with shrubs and hedges the town's buildings, trees
    and cars are those of the same town without them. They stand on the terrain (their top the given
    height above it), clear of the buildings, and the airborne lidar labels them vegetation."""
    import shapely

    from gsrecon.synth import render, sensors
    from gsrecon.synth.scene import SHRUB

    plain = build_scene(preset("tiny", seed=3))
    town = build_scene(preset("tiny", seed=3, shrubs_per_lot=4.0, hedge_fraction=1.0))
    assert not plain.shrubs and not (plain.tri_semantic == SHRUB).any()
    kinds = [s.kind for s in town.shrubs]
    assert kinds.count("hedge") >= 2 and kinds.count("shrub") >= 3, kinds
    keep = town.tri_semantic != SHRUB
    np.testing.assert_array_equal(town.tri_semantic[keep], plain.tri_semantic)
    np.testing.assert_array_equal(town.vertices[: len(plain.vertices)], plain.vertices)
    assert [t.crown_center.tolist() for t in town.trees] == [t.crown_center.tolist() for t in plain.trees]
    fp = shapely.union_all([shapely.Polygon(b.vertices[b.faces[i][0], :2]) for b in town.buildings
                            for i, s in enumerate(b.face_semantic) if s == "GroundSurface"])
    for k, sh in enumerate(town.shrubs):
        v = town.vertices[np.unique(town.triangles[(town.tri_semantic == SHRUB) & (town.tri_object == k)])]
        top = v[:, 2].max() - town.terrain.z(sh.base[None, :2])[0]
        assert top == pytest.approx(sh.size_m[2], abs=0.25 * sh.size_m[2]), sh.id
        assert v[:, 2].min() < town.terrain.z(v[:, :2]).max(), f"{sh.id} floats"
        assert fp.distance(shapely.MultiPoint(v[:, :2]).convex_hull) > 0.3, sh.id
    als = sensors.simulate_als(town, render.Renderer(town), np.random.default_rng([3, 2]))
    cls = als.fields["classification"]
    inside = np.zeros(len(als.xyz), dtype=bool)           # returns within a bush's outline, above its foot
    for sh in town.shrubs:
        c, s = np.cos(sh.heading_rad), np.sin(sh.heading_rad)
        d = als.xyz[:, :2] - sh.base[:2]
        u, w = d @ [c, s], d @ [-s, c]
        inside |= (u / (sh.size_m[0] / 2)) ** 2 + (w / (sh.size_m[1] / 2)) ** 2 < 0.6
    low = inside & (als.xyz[:, 2] - town.terrain.z(als.xyz[:, :2]) > 0.3)
    assert low.sum() > 100 and np.isin(cls[low], [3, 4, 5]).mean() > 0.95
