"""Trees told from roofs: the cloud's ASPRS classes when it has them, the point rule when it has not
(gsrecon.geom.vegetation), the statuses of weak models, and the score against a classified cloud."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsrecon.cli import main
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.geom.buildings import model_status, reconstruct
from gsrecon.geom.classes import class_use, ground_class_use
from gsrecon.geom.vegetation import VegetationConfig, point_vegetation


def gable(rng, x0, y0, length=14.0, width=9.0, eave=6.0, ridge=8.5, density=12.0, noise=0.03):
    """Lidar on a gable roof (ridge along x), class 6, single returns."""
    n = int(length * width * density)
    xy = rng.uniform(0, 1, (n, 2)) * [length, width]
    z = ridge - (ridge - eave) * np.abs(xy[:, 1] - width / 2) / (width / 2) + rng.normal(0, noise, n)
    return np.column_stack([xy + [x0, y0], z])


def crown(rng, cx, cy, cz, r=3.2, density=12.0):
    """Lidar on a tree crown: first returns on a rough upper shell, second returns inside it and on the
    ground below; class 5."""
    n = int(2 * np.pi * r * r * density)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.abs(d[:, 2])
    first = np.array([cx, cy, cz]) + d * r * rng.uniform(0.8, 1.15, (n, 1))
    inner = np.array([cx, cy, cz]) + d * r * rng.uniform(0.2, 0.8, (n, 1))
    return first, inner


def site(rng=None):
    """A flat site with two gable roofs and three crowns, one touching a roof's eave: (xyz, classes,
    number_of_returns)."""
    rng = rng or np.random.default_rng(0)
    g = rng.uniform(0, 60, (12_000, 2))
    parts = [(np.column_stack([g, rng.normal(0, 0.03, len(g))]), 2, 1)]
    parts += [(gable(rng, 8, 10), 6, 1), (gable(rng, 34, 36, length=16, width=10), 6, 1)]
    for cx, cy, cz in ((15, 24.0, 7.0), (45, 15, 6.5), (30, 50, 7.5)):     # the first touches the first roof
        first, inner = crown(rng, cx, cy, cz)
        parts += [(first, 5, 2), (inner, 5, 2)]
    xyz = np.concatenate([p for p, _, _ in parts])
    cls = np.concatenate([np.full(len(p), c, np.uint8) for p, c, _ in parts])
    nr = np.concatenate([np.full(len(p), r, np.uint8) for p, _, r in parts])
    return xyz, cls, nr


def site_las(path, *, classes=True):
    import laspy

    xyz, cls, nr = site()
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.offsets, header.scales = [2_600_000.0, 1_200_000.0, 0.0], [0.001, 0.001, 0.001]
    from gsrecon.core.crs import parse_crs

    header.add_crs(parse_crs("EPSG:2056"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0] + 2_600_000.0, xyz[:, 1] + 1_200_000.0, xyz[:, 2]
    las.classification = cls if classes else np.ones(len(cls), np.uint8)
    las.number_of_returns = nr
    las.return_number = np.where(nr > 1, 1 + (np.arange(len(nr)) % 2), 1).astype(np.uint8)
    las.write(str(path))
    return path


@pytest.mark.parametrize("returns", [True, False])
def test_point_rule_tells_crowns_from_roofs(returns):
    xyz, cls, nr = site()
    tall = xyz[:, 2] > 2.5
    veg = point_vegetation(xyz[tall], VegetationConfig(), number_of_returns=nr[tall] if returns else None)
    c = cls[tall]
    assert veg[c == 5].mean() > 0.9, "crown points kept as roofs"
    assert veg[c == 6].mean() < 0.03, "roof points taken for vegetation"


def test_point_rule_keeps_a_rough_roof_that_the_laser_does_not_enter():
    """Old tiles, small structures: a roof rougher than max_roughness_m but of single returns is a roof
    where return numbers say something, and vegetation where the cloud has none."""
    rng = np.random.default_rng(3)
    roof = gable(rng, 0, 0, noise=0.14)
    first, inner = crown(rng, 30, 5, 7.0)
    xyz = np.concatenate([roof, first, inner])
    nr = np.r_[np.ones(len(roof)), np.full(len(first) + len(inner), 2)].astype(np.uint8)
    with_returns = point_vegetation(xyz, number_of_returns=nr)
    assert with_returns[:len(roof)].mean() < 0.05 and with_returns[len(roof):].mean() > 0.9
    assert point_vegetation(xyz)[:len(roof)].mean() > 0.5          # roughness alone cannot tell


def test_a_noisy_roof_of_a_cloud_that_records_returns_is_judged_by_them_without_a_multiple_return_of_its_own():
    """A noisy lidar roof whose crowns are out (a tree mask took every multiple return above the ground):
    the points left are single returns, and whether the file records returns is the whole cloud's to say.
    Judged by roughness alone, its ridge (as rough as a crown at 10-12 cm of noise) would go."""
    rng = np.random.default_rng(5)
    roof = gable(rng, 0, 0, noise=0.12, density=8.0)
    ones = np.ones(len(roof), np.uint8)
    assert point_vegetation(roof, number_of_returns=ones, recorded=True).mean() < 0.01
    assert point_vegetation(roof, number_of_returns=ones).mean() > 0.2      # the points alone say nothing


def test_the_buildings_stage_reads_returns_from_the_whole_cloud_beside_a_tree_mask():
    from gsrecon.core.frames import RasterGrid
    from gsrecon.geom.ground import ground_filter

    rng = np.random.default_rng(7)
    g = rng.uniform(0, 40, (12_000, 2))
    ground = np.column_stack([g, rng.normal(0, 0.03, len(g))])
    roof = gable(rng, 6, 8, noise=0.12, density=8.0)
    first, inner = crown(rng, 30, 30, 7.0)
    xyz = np.concatenate([ground, roof, first, inner])
    nr = np.r_[np.ones(len(ground) + len(roof)), np.full(len(first) + len(inner), 2)].astype(np.uint8)
    grid = RasterGrid(x0=0.0, y0=40.0, gsd_m=0.5, width=80, height=80)
    mask = np.zeros((80, 80), np.uint8)
    mask[:(40 - 24) * 2, 24 * 2:] = 1                  # x >= 24, y >= 24: the crown
    res = reconstruct(xyz, ground_filter(xyz), tree_mask=mask, mask_grid=grid, number_of_returns=nr)
    (building,) = res.models
    assert building.n_points >= 0.97 * len(roof), "the noisy ridge taken for vegetation"


def test_the_roof_under_a_tree_mask_is_the_roof_s_and_the_crown_over_it_stays_vegetation():
    """A crown overhangs a gable roof's east end; the tree mask (its outline in plan) covers 2.5 m of the
    roof, whose points the laser still reached beside and through the crown. They are readmitted, from
    the mask's edge inward, but for a band along the ridge (as rough as a crown across it); the crown's own
    points are not."""
    from gsrecon.geom.vegetation import roof_under_mask

    rng = np.random.default_rng(9)
    roof = gable(rng, 0, 0)                                    # x 0-14, y 0-9, eaves 6 m, ridge 8.5 m
    first, inner = crown(rng, 15.0, 4.5, 9.0)
    xyz = np.concatenate([roof, first, inner])
    masked = np.hypot(xyz[:, 0] - 15.0, xyz[:, 1] - 4.5) <= 3.5
    is_roof = np.arange(len(xyz)) < len(roof)
    assert (masked & is_roof).sum() > 100
    back = roof_under_mask(xyz, masked)
    face = np.abs(xyz[:, 1] - 4.5) > 0.5              # off the ridge, where a neighbourhood spans both faces
    assert back[masked & is_roof & face].mean() > 0.97, "the roof under the mask left out"
    assert back[masked & is_roof].mean() > 0.8
    assert back[~is_roof].mean() < 0.01, "crown points taken for roof"
    assert not back[~masked].any()


def test_a_building_under_an_overhanging_crown_keeps_its_outline_on_lidar():
    """The buildings stage with a tree mask over a crown that overhangs a roof's east end: on lidar (the
    file records returns) the roof's points under the mask are the roof's and the footprint is whole; on a
    cloud without returns (photogrammetry, where nothing under a crown is seen) the mask keeps them out."""
    import shapely

    from gsrecon.core.frames import RasterGrid
    from gsrecon.geom.ground import ground_filter

    rng = np.random.default_rng(13)
    g = rng.uniform(0, 40, (16_000, 2))
    ground = np.column_stack([g, rng.normal(0, 0.03, len(g))])
    roof = gable(rng, 6, 8)                                     # x 6-20, y 8-17
    first, inner = crown(rng, 21.0, 12.5, 9.0)
    xyz = np.concatenate([ground, roof, first, inner])
    nr = np.r_[np.ones(len(ground) + len(roof)), np.full(len(first) + len(inner), 2)].astype(np.uint8)
    grid = RasterGrid(x0=0.0, y0=40.0, gsd_m=0.25, width=160, height=160)
    cx, cy = (np.arange(160) + 0.5) * 0.25, 40.0 - (np.arange(160) + 0.5) * 0.25
    mask = (np.hypot(cx[None, :] - 21.0, cy[:, None] - 12.5) <= 3.5).astype(np.uint8)
    truth = shapely.box(6, 8, 20, 17)

    def iou(**kw):
        res = reconstruct(xyz, ground_filter(xyz), tree_mask=mask, mask_grid=grid, **kw)
        (b,) = res.models
        return b.footprint.intersection(truth).area / b.footprint.union(truth).area, res.removed["roof_under_mask"]

    lidar, back = iou(number_of_returns=nr)
    assert lidar > 0.95 and back > 0.8 * (np.hypot(roof[:, 0] - 21.0, roof[:, 1] - 12.5) <= 3.5).sum()
    images, none = iou()
    assert images < 0.92 and none == 0


def test_point_rule_takes_a_crown_that_only_some_pulses_enter():
    """A leafy crown beside a roof: 40 % of its first returns are multiple returns (the synthetic town's
    penetration), the rest single returns as rough as they are. The point rule takes the crown's single
    returns too, where the laser entered nearby; the roof it touches, of single returns, stays a roof."""
    rng = np.random.default_rng(11)
    roof = gable(rng, 0, 0)
    shell = leafy_crown(rng, 17.0, 4.5, 7.5)                  # touches the roof's east gable end
    entered = rng.random(len(shell)) < 0.4
    inner = shell[entered] - [0.0, 0.0, 1.5] + rng.normal(0, 0.3, (int(entered.sum()), 3))
    xyz = np.concatenate([roof, shell, inner])
    nr = np.r_[np.ones(len(roof)), np.where(entered, 2, 1), np.full(len(inner), 2)].astype(np.uint8)
    veg = point_vegetation(xyz, number_of_returns=nr)
    single = np.r_[np.zeros(len(roof), bool), ~entered, np.zeros(len(inner), bool)]
    assert veg[len(roof):].mean() > 0.9, "crown points kept as roofs"
    assert veg[single].mean() > 0.9, "the crown's single returns kept as roofs"
    assert veg[:len(roof)].mean() < 0.03, "roof points taken for vegetation"


def test_class_use_modes():
    h = np.r_[np.zeros(100), np.full(100, 6.0)]
    cls = np.r_[np.full(100, 2), np.full(100, 6)].astype(np.uint8)
    assert class_use(cls, h, "auto", 2.5).used and class_use(cls, h, "use", 2.5).used
    assert not class_use(cls, h, "ignore", 2.5).used
    unclassified = np.ones(200, np.uint8)
    auto = class_use(unclassified, h, "auto", 2.5)
    assert not auto.used and "fewer than 50" in auto.reason
    with pytest.raises(InputDataError, match="--classes use, but the cloud has 0 building"):
        class_use(unclassified, h, "use", 2.5)
    flat = class_use(np.full(200, 6, np.uint8), np.zeros(200), "auto", 2.5)    # "buildings" lying on the ground
    assert not flat.used and "do not look like ASPRS" in flat.reason
    with pytest.raises(InputDataError, match="no classification field"):
        class_use(None, h, "use", 2.5)
    with pytest.raises(ConfigError, match="choose auto, use or ignore"):
        class_use(cls, h, "sometimes", 2.5)
    with pytest.raises(ConfigError):
        VegetationConfig(vote=1.5)
    with pytest.raises(ConfigError, match="choose auto .* or never"):
        VegetationConfig(points="always")
    from gsrecon.geom.vegetation import rule_applies

    assert rule_applies(VegetationConfig()) and not rule_applies(VegetationConfig(points="never"))


def test_model_status_says_fallback_and_poor_fit():
    assert model_status("2.2", "2.2", 0.1, 0.5, [], "") == "ok"
    assert model_status("1.2", "2.2", 0.1, 0.5, [], "no roof plane found").startswith("fallback to LoD1.2 (no roof")
    assert model_status("2.2", "2.2", 0.8, 0.5, [], "") == "poor fit (roof RMSE 0.80 m > 0.5 m)"
    assert model_status("2.2", "2.2", 0.1, 0.5, ["open shell"], "") == "invalid solid"


@pytest.mark.parametrize("mode", ["auto", "ignore"])
def test_buildings_on_a_classified_site_with_and_without_its_classes(tmp_path, mode, capsys):
    from gsrecon.core.io.clouds import read_las
    from gsrecon.eval.classified import score_against_classes

    cloud = site_las(tmp_path / "site.las")
    out = tmp_path / mode
    assert main(["buildings", str(cloud), "--out", str(out), "--classes", mode, "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["classes"]["used"] == (mode == "auto")
    assert ("classes: used" if mode == "auto" else "classes: not used") in capsys.readouterr().out
    fps = json.loads((out / "footprints.geojson").read_text())["features"]
    models = [f for f in fps if f["properties"]["model"]]
    assert len(models) == 2, [f["properties"]["status"] for f in fps]        # the crowns are no buildings
    las = read_las(cloud)
    score = score_against_classes(out, las.xyz, las.fields["classification"])
    assert score["recall"] > 0.95 and score["vegetation_area_share"] < 0.03
    assert score["distance_median_m"] < 0.1


def leafy_crown(rng, cx, cy, cz, r=3.5, density=12.0, depth=0.6):
    """A crown the laser does not enter (leaf-on): single returns up to ``depth`` inside its upper shell,
    rough (0.17 m RMS) but not rougher than twice the point rule's ``max_roughness_m``."""
    n = int(2 * np.pi * r * r * density)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.abs(d[:, 2])
    return np.array([cx, cy, cz]) + d * (r - rng.uniform(0, depth, (n, 1)))


def test_a_cluster_its_roof_planes_do_not_hold_is_vegetation():
    """The point rule lets a leafy crown's single returns through (too smooth for vegetation one by one);
    the cluster they make is no roof: its grown planes hold less than half of its points and none is a roof
    face, and it gets no model, saying why. The gable roofs keep theirs, and so does a shed under a larger
    leafy crown (its planes hold less than half of the cluster, but they are roof faces); with the test
    off, the lone crown is a building too."""
    import dataclasses

    from gsrecon.geom.buildings import BuildingsConfig, reconstruct
    from gsrecon.geom.ground import ground_filter

    rng = np.random.default_rng(5)
    xyz, cls, nr = site(rng)
    shed = gable(rng, 4, 44, length=6.0, width=5.0, eave=3.5, ridge=4.5)
    leafy = [leafy_crown(rng, 52, 55, 6.0), leafy_crown(rng, 7, 54.5, 3.0, r=5.5)]    # alone; by the shed
    xyz = np.concatenate([xyz, shed, *leafy])
    nr = np.concatenate([nr, np.ones(len(shed) + sum(map(len, leafy)), np.uint8)])
    tall = xyz[:, 2] > 2.5
    through = ~point_vegetation(xyz[tall], number_of_returns=nr[tall])[-len(leafy[1]) - len(leafy[0]):]
    assert through.mean() > 0.5, "the scene needs crowns the point rule keeps as roof"
    g = ground_filter(xyz)
    cfg = BuildingsConfig(classes="ignore")
    res = reconstruct(xyz, g, cfg, number_of_returns=nr)
    by_status = {r.id: r.status for r in res.records}
    modelled = [r for r in res.records if r.solid is not None]
    assert len(modelled) == 3, by_status
    assert all(abs(r.footprint.centroid.y - 55) > 5 or r.footprint.centroid.x < 20 for r in modelled)
    veg = [r for r in res.records if r.status.startswith("vegetation-like")]
    assert len(veg) == 1 and abs(veg[0].footprint.centroid.y - 55) < 2, by_status
    share = float(veg[0].status.split("hold ")[1].split("%")[0]) / 100
    assert share < cfg.vegetation.min_plane_support
    shed_rec = [r for r in modelled if r.footprint.centroid.x < 15 and r.footprint.centroid.y > 40]
    assert len(shed_rec) == 1 and shed_rec[0].n_points > 2 * len(shed)        # the crown is in its cluster
    off = dataclasses.replace(cfg, vegetation=dataclasses.replace(cfg.vegetation, min_plane_support=0.0))
    assert sum(r.solid is not None for r in reconstruct(xyz, g, off, number_of_returns=nr).records) == 4


def test_the_support_test_grows_its_planes_on_each_points_own_normal(monkeypatch):
    """With ``roofplanes.normal_choices`` > 1 the plane-support test still grows a cluster's planes on each
    point's own normal, and the model grows its own on the chosen normals (the flattest of the neighbours'
    neighbourhoods, which make a crown look flat too): on a lone crown, planes grown on the chosen normals
    hold more than twice as many of its points."""
    import gsrecon.geom.buildings as B
    import gsrecon.geom.lod22 as L
    from gsrecon.geom.ground import ground_filter
    from gsrecon.geom.roofplanes import RoofPlaneConfig, grow_roof_planes

    rng = np.random.default_rng(5)
    xyz, _, nr = site(rng)
    crown = leafy_crown(rng, 52, 55, 6.0)
    xyz = np.concatenate([xyz, crown])
    nr = np.concatenate([nr, np.ones(len(crown), np.uint8)])
    calls = {"support": [], "model": []}

    def spy(key):
        def grow(pts, rp, spacing_m=None):
            calls[key].append(rp.normal_choices)
            return grow_roof_planes(pts, rp, spacing_m=spacing_m)
        return grow

    monkeypatch.setattr(B, "grow_roof_planes", spy("support"))
    monkeypatch.setattr(L, "grow_roof_planes", spy("model"))
    cfg = B.BuildingsConfig(classes="ignore", roofplanes=RoofPlaneConfig(normal_choices=12),
                            parallel=B.ParallelConfig(workers=1))
    res = B.reconstruct(xyz, ground_filter(xyz), cfg, number_of_returns=nr)
    assert any(r.solid is not None for r in res.records)
    assert calls["support"] and set(calls["support"]) == {1}
    assert calls["model"] and set(calls["model"]) == {12}
    support = [sum(map(len, (p.index for p in grow_roof_planes(crown, RoofPlaneConfig(normal_choices=k)))))
               for k in (1, 12)]
    assert support[1] > 2 * support[0]


def test_classes_use_on_an_unclassified_cloud_is_a_clear_error(tmp_path, capsys):
    cloud = site_las(tmp_path / "plain.las", classes=False)
    rc = main(["buildings", str(cloud), "--out", str(tmp_path / "out"), "--classes", "use", "-q"])
    err = capsys.readouterr().err
    assert rc != 0 and "plain.las" in err and "--classes use, but the cloud has 0 building (class 6)" in err
    assert "Traceback" not in err and not (tmp_path / "out" / "buildings.city.json").exists()


def test_ground_takes_the_providers_class_2_when_there_is_one(tmp_path, capsys):
    from gsrecon.core.io.clouds import read_las

    cloud = site_las(tmp_path / "site.las")
    assert main(["ground", str(cloud), "--out", str(tmp_path / "g"), "-q"]) == 0
    assert "the cloud's own classes" in capsys.readouterr().out
    out = read_las(tmp_path / "g" / "ground.las")
    src = read_las(cloud)
    assert np.array_equal(out.fields["classification"] == 2, src.fields["classification"] == 2)
    assert main(["ground", str(cloud), "--out", str(tmp_path / "f"), "--classes", "ignore", "-q"]) == 0
    assert "cloth" in capsys.readouterr().out                     # the filter ran
    plain = site_las(tmp_path / "plain.las", classes=False)
    assert main(["ground", str(plain), "--out", str(tmp_path / "p"), "-q"]) == 0
    assert "cloth" in capsys.readouterr().out                     # no class 2: the filter
    rc = main(["ground", str(plain), "--out", str(tmp_path / "u"), "--classes", "use", "-q"])
    err = capsys.readouterr().err
    assert rc != 0 and "--classes use, but the cloud has 0 ground (class 2) points" in err
    assert ground_class_use(np.full(1000, 2), "auto").used and not ground_class_use(np.ones(1000), "auto").used


def test_a_roof_plane_over_points_from_inside_a_crown_is_a_crowns_patch():
    """Over a roof, the points lie on its plane (a chimney or a dormer stands above it); over a crown's
    patch, most do not, and many came back from inside the crown, below it."""
    from shapely import box

    from gsrecon.geom.vegetation import crown_planes

    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 10, (400, 2))
    z = np.full(400, 10.0) + rng.normal(0, 0.03, 400)
    roof = np.column_stack([xy, z])
    dormer = roof.copy()
    dormer[:160, 2] += 1.5                                                     # 40 % above: on a dormer
    lower = roof.copy()
    lower[:180, 2] -= 2.0                                                      # 45 % below: a lower roof's cells
    patch = roof.copy()
    patch[:140, 2] += rng.uniform(0.3, 0.8, 140)                               # 35 % above, 35 % below
    patch[140:280, 2] -= rng.uniform(0.5, 2.5, 140)
    flat = [(np.array([0.0, 0.0, 1.0]), -10.0)]
    cfg = VegetationConfig()
    for pts, want in [(roof, []), (dormer, []), (lower, []), (patch, [0])]:
        assert crown_planes([(box(0, 0, 10, 10), 0)], flat, pts, 0.15, cfg) == want
    assert crown_planes([(box(0, 0, 10, 10), 0)], flat, patch, 0.15, VegetationConfig(crown_on=0)) == []
    assert crown_planes([(box(20, 20, 30, 30), 0)], flat, patch, 0.15, cfg) == []     # no point over it
    with pytest.raises(ConfigError, match="crown_depth_m must be positive"):
        VegetationConfig(crown_depth_m=0)
    with pytest.raises(ConfigError, match="crown_below"):
        VegetationConfig(crown_below=1.5)
    with pytest.raises(ConfigError, match="crown_rounds must be >= 1"):
        VegetationConfig(crown_rounds=0)


def test_a_plane_whose_points_fill_its_band_is_a_crowns_patch():
    """A plane through a crown's upper shell holds few of the points over it, and those it holds spread
    over its tolerance band; a roof's lie on it as the building's main roof's do, under a crown too. Where
    the main roof's points fill the band themselves (a noisy cloud, a rough real roof), the scatter says
    nothing; nor with crown_scatter off."""
    from shapely import box

    from gsrecon.geom.vegetation import crown_planes

    rng = np.random.default_rng(5)

    def roof(x0, n, noise):
        xy = rng.uniform([x0, 0], [x0 + 10, 10], (n, 2))
        return np.column_stack([xy, 10.0 + rng.normal(0, noise, n)])

    main, noisy = roof(0, 600, 0.03), roof(0, 600, 0.10)
    shell = roof(10, 400, 0.0)
    shell[:, 2] += rng.uniform(-0.15, 0.15, 400)                  # 35 % fill the 0.15 m band,
    shell[140:340, 2] += rng.uniform(0.3, 1.0, 200)               # 50 % above it,
    shell[340:, 2] -= rng.uniform(0.3, 1.0, 60)                   # 15 % below: not deep
    under = roof(10, 400, 0.03)                                   # a roof, 55 % of it under a crown
    under[180:, 2] += rng.uniform(0.5, 3.0, 220)
    flat = [(np.array([0.0, 0.0, 1.0]), -10.0)] * 2
    regions = [(box(0, 0, 10, 10), 0), (box(10, 0, 20, 10), 1)]
    cfg = VegetationConfig()
    for pts, want in [(np.vstack([main, under]), []), (np.vstack([main, shell]), [1]),
                      (np.vstack([noisy, shell]), [])]:                  # the band RMS 0.087 < 1.5 x 0.074
        assert crown_planes(regions, flat, pts, 0.15, cfg) == want
    assert crown_planes(regions, flat, np.vstack([main, shell]), 0.15, VegetationConfig(crown_scatter=False)) == []


def test_points_below_a_plane_on_the_plane_of_a_region_beside_it_are_no_crowns_depth():
    """A region of the partition that holds, below its plane, points of a neighbouring roof plane (the
    partition put the line between two faces of a hip a little off: swissSURFACE3D's largest building, all
    its points class 6 and single returns) is no crown's patch; the same points lying on no plane of the
    model (returns from inside a crown) are its depth."""
    from shapely import box

    from gsrecon.geom.vegetation import crown_planes

    rng = np.random.default_rng(3)
    main_xy = rng.uniform([0, 0], [10, 10], (600, 2))
    main = np.column_stack([main_xy, 10.0 + rng.normal(0, 0.03, 600)])
    face = (np.array([-0.5, 0.0, 1.0]) / np.sqrt(1.25), None)
    face = (face[0], float(-face[0] @ [10.0, 0.0, 10.5]))      # rises from 10.5 m at x = 10
    xy = rng.uniform([10, 0], [12, 10], (200, 2))
    z = 10.5 + 0.5 * (xy[:, 0] - 10)
    on_face = np.column_stack([xy[:70], z[:70] + rng.normal(0, 0.03, 70)])
    on_main = np.column_stack([xy[70:150], 10.0 + rng.normal(0, 0.03, 80)])        # 0.5-1.5 m below the face
    rest = np.column_stack([xy[150:], z[150:] + rng.uniform(0.3, 0.6, 50)])
    flat = (np.array([0.0, 0.0, 1.0]), -10.0)
    regions = [(box(0, 0, 10, 10), 0), (box(10, 0, 12, 10), 1)]
    cfg = VegetationConfig()
    assert crown_planes(regions, [flat, face], np.vstack([main, on_face, on_main, rest]), 0.15, cfg) == []
    inside = on_main.copy()
    inside[:, 2] = z[70:150] - rng.uniform(0.4, 1.5, 80)                         # between the planes
    inside[:, 2] = np.where(np.abs(inside[:, 2] - 10.0) <= 0.2, inside[:, 2] + 0.5, inside[:, 2])
    assert crown_planes(regions, [flat, face], np.vstack([main, on_face, inside, rest]), 0.15, cfg) == [1]
    # only the planes of the regions beside it explain a region's points: a crown's depth lying on the
    # plane of a roof elsewhere (a flat roof 0.8 m lower, 10 m away) is still its depth
    layer = on_main.copy()
    layer[:, 2] = 9.2
    far = (np.array([0.0, 0.0, 1.0]), -9.2)
    regions3 = regions + [(box(22, 0, 30, 10), 2)]
    far_pts = np.column_stack([rng.uniform([22, 0], [30, 10], (300, 2)), np.full(300, 9.2)])
    assert crown_planes(regions3, [flat, face, far], np.vstack([main, on_face, layer, rest, far_pts]), 0.15,
                        cfg) == [1]


def flat_crown(rng, cx, cy, top, r=3.5, depth=1.2, density=12.0):
    """Lidar on a broad crown: a rough, gently curved top and 40 % of the returns from inside it."""
    n = int(np.pi * r * r * density)
    a, q = rng.uniform(0, 2 * np.pi, n), np.sqrt(rng.uniform(0, 1, n)) * r
    z = top - depth * (q / r) ** 2 - rng.uniform(0, 0.25, n)
    inner = rng.random(n) < 0.4
    z[inner] -= rng.uniform(0.5, 2.5, inner.sum())
    return np.column_stack([cx + q * np.cos(a), cy + q * np.sin(a), z])


@pytest.mark.parametrize("seed", [1, 2])
def test_the_planes_of_a_crown_beside_a_roof_are_left_out_of_its_model(seed):
    """A crown in the cluster of a gable roof makes planes of its own; where the point rule runs, the
    model is made again without them: the gable's two faces, over the footprint without the crown's regions
    on its outline (most of the crown: 20.5 m of footprint for a 14 m gable). A cluster that is a crown
    alone is vegetation-like."""
    from shapely import Point, box

    from gsrecon.geom.lod22 import lod22_solid

    rng = np.random.default_rng(seed)
    pts = np.vstack([gable(rng, 0, 0), flat_crown(rng, 17.0, 4.5, 9.5)])
    fp = box(0, 0, 20.5, 9)
    plain = lod22_solid("b", fp, 0.0, pts)
    kept = lod22_solid("b", fp, 0.0, pts, crowns=VegetationConfig())
    assert plain.solid is not None and len(plain.partition.regions) > 2
    assert kept.solid is not None and len(kept.partition.regions) == 2 and "crown plane(s) left out" in kept.note
    normals = sorted(round(float(kept.planes[k][0][1]), 1) for _, k in kept.partition.regions)
    assert normals == [-0.5, 0.5]                                  # the gable's two faces (29 deg slopes)
    assert kept.footprint is not None and "their edge cut off" in kept.note
    assert 0.95 * 14 * 9 < kept.footprint.area < 0.8 * fp.area and kept.footprint.contains(Point(13.0, 4.5))
    assert all(kept.footprint.buffer(1e-6).contains(p) for p, _ in kept.partition.regions)
    whole = lod22_solid("b", fp, 0.0, pts, crowns=VegetationConfig(crown_cut=False))
    assert whole.footprint is None and "crown plane(s) left out" in whole.note
    alone = lod22_solid("t", Point(17.0, 4.5).buffer(3.5), 0.0, flat_crown(rng, 17.0, 4.5, 9.5),
                        crowns=VegetationConfig())
    assert alone.solid is None and alone.vegetation and alone.note.startswith("vegetation-like")


def test_a_field_of_ones_is_no_lidar(monkeypatch):
    """A photogrammetric LAS may carry ``number_of_returns`` 1 for every point (OpenDroneMap's does): the
    buildings stage treats it as the image-based cloud it is (the image cloud's crown-share limit, no
    readmission under a mask), as it does a cloud without the field; a laser's field, with pulses of one
    return and of more, is lidar."""
    import gsrecon.geom.buildings as B
    from gsrecon.geom.ground import ground_filter
    from gsrecon.geom.vegetation import records_returns, uses_returns

    mixed = np.r_[np.ones(50), np.full(10, 2)].astype(np.uint8)
    assert records_returns(mixed) and not records_returns(np.ones(60, np.uint8))
    assert not records_returns(np.full(60, 2, np.uint8)) and not records_returns(None)
    assert uses_returns(VegetationConfig(), mixed) and not uses_returns(VegetationConfig(returns=False), mixed)
    seen = []
    real = B.crown_max_share_for
    monkeypatch.setattr(B, "crown_max_share_for", lambda cfg, lidar: seen.append(lidar) or real(cfg, lidar))
    xyz, _, nr = site()
    for returns in (np.ones(len(xyz), np.uint8), None, nr):
        reconstruct(xyz, ground_filter(xyz), number_of_returns=returns)
    assert seen == [False, False, True]


def test_only_the_crown_regions_on_the_outline_leave_the_footprint():
    """A crown's region reaching the footprint's outline is cut off (the largest piece left); one inside it
    stays (the roof goes on under the crown); a cut that would leave less than half keeps the footprint."""
    from shapely import box

    from gsrecon.geom.lod22 import _without_crown_edges

    fp = box(0, 0, 20, 10)
    regions = [(box(0, 0, 14, 10), 0), (box(14, 0, 20, 10), 1), (box(5, 4, 7, 6), 2)]
    cut = _without_crown_edges(fp, regions, {1, 2})
    assert cut.area == pytest.approx(140.0) and cut.bounds == (0.0, 0.0, 14.0, 10.0)
    assert _without_crown_edges(fp, regions, {2}) is None                # inside: stays
    assert _without_crown_edges(fp, [(box(0, 0, 12, 10), 0)], {0}) is None   # 40 % left: stays whole


def test_tall_hedges_and_bushes_of_a_town_without_its_mask_or_classes_are_no_buildings():
    """Hedges 2.6-3.5 m tall (above the candidates' 2.5 m) along every lot and bushes on the lawns of a town
    run without its tree mask and without classes: each building has its model, none stands on a hedge."""
    import shapely

    from gsrecon.geom.buildings import BuildingsConfig, reconstruct
    from gsrecon.geom.ground import ground_filter
    from gsrecon.synth import preset, render, sensors
    from gsrecon.synth.scene import build_scene

    town = build_scene(preset("tiny", seed=4, shrubs_per_lot=2.0, hedge_fraction=1.0, hedge_height_m=(2.6, 3.5)))
    hedges = [s for s in town.shrubs if s.kind == "hedge"]
    assert len(hedges) >= 3
    als = sensors.simulate_als(town, render.Renderer(town), np.random.default_rng([4, 2]))
    over = (als.xyz[:, 2] - town.terrain.z(als.xyz[:, :2])) > 2.5
    outline = shapely.union_all([shapely.Point(*s.base[:2]).buffer(1.0).union(shapely.LineString(
        [s.base[:2] - 0.5 * s.size_m[0] * np.array([np.cos(s.heading_rad), np.sin(s.heading_rad)]),
         s.base[:2] + 0.5 * s.size_m[0] * np.array([np.cos(s.heading_rad), np.sin(s.heading_rad)])]).buffer(
        s.size_m[1] / 2)) for s in hedges])
    assert shapely.contains_xy(outline, als.xyz[over, 0], als.xyz[over, 1]).sum() > 100, "the hedges must be tall"
    res = reconstruct(als.xyz, ground_filter(als.xyz), BuildingsConfig(), classes=None,
                      number_of_returns=als.fields["number_of_returns"])
    models = [r for r in res.records if r.solid is not None]
    assert len(models) == len(town.buildings)
    for r in models:
        assert r.footprint.intersection(outline).area < 0.1 * r.footprint.area, r.id


def test_crown_planes_that_would_take_most_of_a_roof_stay_where_nothing_lies_below_them(monkeypatch):
    """On an image-based cloud (no return numbers) a rough roof's faces can pass the crown-plane test: a
    model whose crown planes would take more than ``crown_max_share`` of its points keeps them, while a crown
    beside a roof (a minority of its points) still comes out. On lidar the limit is off (auto: 1)."""
    from shapely import box

    import gsrecon.geom.lod22 as L
    from gsrecon.geom.vegetation import IMAGE_CROWN_MAX_SHARE, crown_max_share_for

    rng = np.random.default_rng(1)
    pts = np.vstack([gable(rng, 0, 0), flat_crown(rng, 17.0, 4.5, 9.5)])
    fp = box(0, 0, 20.5, 9)
    capped = VegetationConfig(crown_max_share=IMAGE_CROWN_MAX_SHARE)
    assert "crown plane(s) left out" in L.lod22_solid("b", fp, 0.0, pts, crowns=capped).note
    plain = L.lod22_solid("b", fp, 0.0, pts)
    # every plane but the first taken for a crown's: most of the roof
    monkeypatch.setattr(L, "crown_planes", lambda regions, planes, *a, **k: list(range(1, len(planes))))
    k = plain.partition.plane_of(pts[:, :2])
    assert (k[k >= 0] != 0).mean() > IMAGE_CROWN_MAX_SHARE
    kept = L.lod22_solid("b", fp, 0.0, pts, crowns=capped)
    assert "left out" not in kept.note and len(kept.partition.regions) == len(plain.partition.regions)
    assert "crown plane(s) left out" in L.lod22_solid("b", fp, 0.0, pts, crowns=VegetationConfig(crown_max_share=1.0)).note
    assert crown_max_share_for(VegetationConfig(), has_returns=True).crown_max_share == 1.0
    assert crown_max_share_for(VegetationConfig(), has_returns=False).crown_max_share == IMAGE_CROWN_MAX_SHARE
    assert crown_max_share_for(VegetationConfig(crown_max_share=0.7), has_returns=False).crown_max_share == 0.7
    with pytest.raises(ConfigError, match="crown_max_share"):
        VegetationConfig(crown_max_share=0.0)
