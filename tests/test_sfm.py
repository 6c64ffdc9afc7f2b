"""SfM and partition on the tiny town: registration, georeferencing, known poses, blocks, bad input."""

import json
import shutil

import numpy as np
import pytest

from gsrecon.cli import main
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.clouds import read_ply
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.sfm import PartitionConfig, SfmConfig, partition, run_sfm
from gsrecon.sfm.colmap import _georeference, load_model, sparse_cloud
from gsrecon.core.io.gcps import ControlPoint, read_gcp_list


@pytest.fixture(scope="module")
def sfm_dir(tiny_town, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "sfm"
    run_sfm(tiny_town / "images", out)
    return out


def true_centres(tiny_town):
    cams = json.loads((tiny_town / "cameras.json").read_text())
    return {im["name"]: np.asarray(im["center"]) for im in cams["images"]}, cams


def gps_of(cams):
    return {im["name"]: im["gps"] for im in cams["images"]}


def _centre_errors(rec, truth):
    return np.array([np.linalg.norm(im.projection_center() - truth[im.name])
                     for im in rec.images.values() if im.has_pose])


def test_registers_and_georeferences(tiny_town, sfm_dir):
    info = json.loads((sfm_dir / "sfm.json").read_text())
    assert info["n_registered"] >= 0.9 * info["n_images"]
    geo = info["georeferencing"]
    # the town's surveyed targets (gcp_list.txt) are used
    assert info["georeferenced"] and geo["method"] == "gcp" and len(geo["gcps_used"]) >= 4, geo
    # residuals 0.12 m, left-out checks 0.31 m (a corner target left out is extrapolated to): what a
    # similarity leaves of the SfM model's own deformation, at 0.15 m per pixel
    assert geo["rmse_m"] < 0.15 and geo["gcp_check_rmse_m"] < 0.5, geo
    assert max(geo["gcp_reprojection_px"].values()) < 2.0       # marks clicked to 0.5 px
    assert geo["camera_centre_rmse_m"] < 3.0                    # the GPS agrees, within its noise
    rec, _ = load_model(sfm_dir)
    truth, cams = true_centres(tiny_town)
    assert np.median(_centre_errors(rec, truth)) < 0.4
    cam = next(iter(rec.cameras.values()))
    assert cam.focal_length_x == pytest.approx(cams["K"][0][0], rel=1e-6)  # known intrinsics kept fixed
    # the sparse points lie on the true surfaces
    gt = read_ply(tiny_town / "gt/surface.ply").xyz
    m = cloud_metrics(read_ply(sfm_dir / "points.ply").xyz, gt, thresholds=(0.2, 0.5))
    assert m.accuracy_median_m < 0.4 and m.precision[0.5] > 0.8
    assert not list(sfm_dir.parent.glob(".sfm.*")), "temporary folder left behind"

    # the same model placed by the GPS centres alone (the fallback): 24 noisy centres average out to
    # well inside their noise, but the scene lands farther from the truth than with the targets
    # (sparse points: median 0.26 m against 0.16 m, within 0.2 m: 34 % against 67 %)
    gps = _georeference(rec, gps_of(cams), None, SfmConfig())
    assert gps["method"] == "camera_centres" and gps["rmse_m"] < 3.0
    assert np.median(_centre_errors(rec, truth)) < 0.6
    m_gps = cloud_metrics(sparse_cloud(rec).xyz, gt, thresholds=(0.2, 0.5))
    assert m.accuracy_median_m < 0.8 * m_gps.accuracy_median_m, (m.accuracy_median_m, m_gps.accuracy_median_m)
    assert m.precision[0.2] > m_gps.precision[0.2] + 0.1, (m.precision[0.2], m_gps.precision[0.2])


def test_too_few_control_points_fall_back_to_gps(tiny_town, sfm_dir):
    rec, _ = load_model(sfm_dir)
    _, points = read_gcp_list(tiny_town / "gcp_list.txt")
    _, cams = true_centres(tiny_town)
    two = dict(list(points.items())[:2])
    geo = _georeference(rec, gps_of(cams), two, SfmConfig())
    assert geo["method"] == "camera_centres" and geo["gcps_used"] == list(two)
    # a target marked in one image only cannot be placed, and says so
    one = {n: ControlPoint(n, cp.xyz, cp.observations[:1]) for n, cp in list(points.items())[:3]}
    geo = _georeference(rec, gps_of(cams), one, SfmConfig())
    assert geo["method"] == "camera_centres" and all("seen in 1 registered image" in v
                                                     for v in geo["gcps_skipped"].values())
    with pytest.raises(InputDataError, match="control-point file not found"):
        run_sfm(tiny_town / "images", tiny_town.parent / "never", gcp_file=tiny_town / "missing.txt")


def test_known_poses_triangulates_in_the_true_frame(tiny_town, tmp_path):
    res = run_sfm(tiny_town / "images", tmp_path / "known", SfmConfig(known_poses=True))
    assert res.n_registered == res.n_images and res.n_points > 1000
    m = cloud_metrics(read_ply(tmp_path / "known/points.ply").xyz, read_ply(tiny_town / "gt/surface.ply").xyz,
                      thresholds=(0.2,))
    assert m.accuracy_median_m < 0.2 and m.precision[0.2] > 0.6


def test_partition_blocks(sfm_dir, tmp_path):
    res = partition(sfm_dir, tmp_path / "part", PartitionConfig(blocks_x=2, blocks_y=2))
    doc = json.loads((tmp_path / "part/blocks.json").read_text())
    assert len(doc["blocks"]) == 4 and len(res.usable) == 4
    cores = np.array([b["core_box"] for b in doc["blocks"]])
    # cores tile the scene without overlap; expanded boxes contain their cores
    area = ((cores[:, 2] - cores[:, 0]) * (cores[:, 3] - cores[:, 1])).sum()
    total = (cores[:, 2].max() - cores[:, 0].min()) * (cores[:, 3].max() - cores[:, 1].min())
    assert area == pytest.approx(total)
    for b in doc["blocks"]:
        e, c = b["expanded_box"], b["core_box"]
        assert e[0] < c[0] and e[1] < c[1] and e[2] > c[2] and e[3] > c[3]
        assert b["n_images"] >= 3 and b["n_points"] == len(b["point_ids"])
    # a stricter ratio assigns fewer images; an impossible one leaves blocks reported, not dropped
    strict = partition(sfm_dir, tmp_path / "p2", PartitionConfig(image_ratio=0.9, min_images=3))
    assert sum(b["n_images"] for b in strict.blocks) < sum(b["n_images"] for b in res.blocks)
    assert len(strict.blocks) == 4 and all(b["status"] for b in strict.blocks)
    assert any(b["status"].startswith("too few images") for b in strict.blocks)


def test_bad_image_folders(tiny_town, tmp_path, caplog):
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted((tiny_town / "images").glob("*.jpg"))[:2]:
        shutil.copy(p, few)
    with pytest.raises(InputDataError, match="at least 3 readable images, found 2"):
        run_sfm(few, tmp_path / "o1")
    bad = tmp_path / "bad"
    shutil.copytree(few, bad)
    (bad / "zz_broken.jpg").write_bytes(b"not a jpeg")
    good = next(bad.glob("*.jpg")).read_bytes()
    (bad / "zz_truncated.jpg").write_bytes(good[: len(good) // 2])
    # unreadable photos are left out, each named in a warning; too few remain here
    with caplog.at_level("WARNING"), pytest.raises(InputDataError, match="at least 3 readable images, found 2 "
                                                                           r"\(2 unreadable\)"):
        run_sfm(bad, tmp_path / "o2")
    assert "zz_broken.jpg: not a readable image" in caplog.text and "zz_truncated.jpg: not a readable image" \
        in caplog.text
    mixed = tmp_path / "mixed"
    shutil.copytree(few, mixed)
    import cv2

    img = cv2.imread(str(next(mixed.glob("*.jpg"))))
    cv2.imwrite(str(mixed / "small.jpg"), cv2.resize(img, (100, 80)))
    with pytest.raises(InputDataError, match="mixed sizes"):
        run_sfm(mixed, tmp_path / "o3")
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o3"))


def test_verification_trials_reach_colmap_and_are_checked(tiny_town, tmp_path, monkeypatch):
    """``sfm.verify_max_trials`` is the RANSAC trial cap of COLMAP's two-view verification (the demo lowers
    it: pairs that do not overlap spend every trial); fewer than one is refused."""
    import pycolmap

    from gsrecon.core.errors import ConfigError

    seen = []

    class Stop(Exception):
        pass

    def match(db, **kw):
        seen.append(kw["verification_options"].ransac.max_num_trials)
        raise Stop

    monkeypatch.setattr(pycolmap, "match_exhaustive", match)
    for trials in (10000, 1234):
        with pytest.raises(Stop):
            run_sfm(tiny_town / "images", tmp_path / f"t{trials}", SfmConfig(verify_max_trials=trials))
    assert seen == [10000, 1234] and SfmConfig().verify_max_trials == 10000
    assert not (tmp_path / "t1234").exists()
    with pytest.raises(ConfigError, match="verify_max_trials"):
        SfmConfig(verify_max_trials=0)


def test_cli_sfm_partition_evaluate(tiny_town, sfm_dir, tmp_path, capsys):
    assert main(["partition", str(sfm_dir), "--out", str(tmp_path / "p"), "--set", "blocks_x=3", "-q"]) == 0
    assert "block_2_1" in capsys.readouterr().out
    assert main(["evaluate", "cloud", "--pred", str(sfm_dir / "points.ply"), "--gt", str(tiny_town),
                 "--out", str(tmp_path / "m.json")]) == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert {"accuracy_mean_m", "completeness_mean_m", "fscore"} <= set(m) and "0.5" in m["fscore"]
    assert main(["partition", str(tmp_path), "--out", str(tmp_path / "p2")]) == 2
    assert "no sparse/ model" in capsys.readouterr().err
