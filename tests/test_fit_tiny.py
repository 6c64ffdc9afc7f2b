"""sfm (known poses) -> partition -> fit -> export on the tiny town, with a small budget: the
artefacts, georeferencing of the outputs, core-box cropping, the Ray executor against the
in-process one, the CLI and its errors. Quality figures come from tools/bench_fit.py."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from tolerances import tol

from gsrecon.cli import main
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.clouds import read_ply
from gsrecon.core.io.rasters import read_geotiff
from gsrecon.sfm import PartitionConfig, SfmConfig, partition, run_sfm
from gsrecon.splat.config import DensifyConfig, ExportConfig, OrthoConfig, quality_config
from gsrecon.splat.export import export_dense, export_ortho
from gsrecon.splat.fit import fit
from gsrecon.splat.gaussians import PARAM_NAMES, Gaussians


def tiny_cfg(**kw):
    from gsrecon.splat.config import PropagationConfig

    base = dict(iterations=24, downscale=4, sh_interval=10, normal_from_iter=5, checkpoint_every=12,
                log_images_every=0, holdout_every=8,
                densify=DensifyConfig(start_iter=5, stop_iter=20, interval=10, reset_interval=0, max_gaussians=20000),
                propagation=PropagationConfig(interval=10, start_iter=5, stop_iter=20, passes=1))
    base.update(kw)
    return quality_config("draft", **base)


@pytest.fixture(scope="module")
def blocks(tiny_town, tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    run_sfm(tiny_town / "images", root / "sfm", SfmConfig(known_poses=True))
    partition(root / "sfm", root / "part", PartitionConfig(blocks_x=2, blocks_y=1, image_ratio=0.1))
    return root


@pytest.fixture(scope="module")
def fitted(blocks):
    res = fit(blocks / "part", blocks / "fit", tiny_cfg())
    return blocks / "fit", res


def test_fit_writes_every_block_and_a_summary(fitted, tiny_town):
    out, res = fitted
    info = json.loads((out / "fit.json").read_text())
    assert [b["block_id"] for b in info["blocks"]] == ["block_0_0", "block_1_0"]
    for b in info["blocks"]:
        assert b["status"] == "ok" and b["n_test"] >= 1 and b["test"]["psnr_db"] > 10
        assert (out / b["gaussians"]).exists() and (out / b["block_id"] / "checkpoints/last.ckpt").exists()
        g = Gaussians.from_ply(out / b["gaussians"])
        assert len(g) == b["n_gaussians"]
        # georeferenced frame on disk: the Gaussians lie over the town, not around the local origin
        xy = g.means.detach().numpy()[:, :2]
        box = b["expanded_box"]
        inside = (xy[:, 0] > box[0] - 20) & (xy[:, 0] < box[2] + 20) & (xy[:, 1] > box[1] - 20) & (xy[:, 1] < box[3] + 20)
        assert inside.mean() > 0.9
    assert res.summary()["fitted"] == 2
    # the scene's held-out images (one in 8, from inside the flight: none on the hull of the
    # camera centres) are in no block's training set, and the merged blocks are scored on them
    from gsrecon.splat.artifacts import camera_centres
    from gsrecon.splat.block import interior_views

    centres = camera_centres(out.parent / "sfm")
    assert len(info["holdout"]) == 3 and set(info["holdout"]) <= set(interior_views(sorted(centres), centres))
    for b in info["blocks"]:
        trained = json.loads((out / b["block_id"] / "metrics.json").read_text())["train_images"]
        assert trained and not set(info["holdout"]) & set(trained)
    assert info["scene_test"]["n_views"] == 3 and info["summary"]["test_psnr_db"] == info["scene_test"]["psnr_db"]
    assert info["scene_test"]["psnr_db"] > 10


def test_export_crops_blocks_to_their_core_boxes_and_renders_ortho(fitted, tiny_town, tmp_path):
    out, _ = fitted
    res = export_dense(out, tmp_path / "dense.ply", ExportConfig(source="centres", min_opacity=0.1, max_scale_m=5.0))
    cloud = read_ply(tmp_path / "dense.ply")
    assert len(cloud) == res.n_points == sum(res.per_block.values()) > 1000
    assert set(cloud.fields) >= {"rgb", "normals"}
    info = json.loads((out / "fit.json").read_text())
    boxes = [b["core_box"] for b in info["blocks"]]
    x = cloud.xyz[:, 0]
    # block_0_0 is west of block_1_0: the points of each block stay in its core box
    n0 = res.per_block["block_0_0"]
    assert (x[:n0] < boxes[0][2] + 1e-6).all() and (x[n0:] >= boxes[1][0] - 1e-6).all()
    oinfo = export_ortho(out, tmp_path / "ortho", OrthoConfig(gsd_m=0.5), bounds=(-20.0, -20.0, 20.0, 20.0))
    ortho_r = read_geotiff(tmp_path / "ortho/ortho.tif")
    ortho, grid = ortho_r.array, ortho_r.grid
    dsm_r = read_geotiff(tmp_path / "ortho/dsm.tif")
    dsm, _ = dsm_r.array, dsm_r.grid
    assert ortho.shape[:2] == dsm.shape == (grid.height, grid.width) == (80, 80)
    assert oinfo["coverage"] > 0.9
    # in the right place and orientation: the rendered orthophoto matches the true one pixel for
    # pixel (a 24-iteration fit is blurry), far better than the truth flipped or shifted
    truth_r = read_geotiff(tiny_town / "ortho/ortho.tif")
    truth, tgrid = truth_r.array, truth_r.grid
    c, r, inside = tgrid.world_to_index(*grid.pixel_to_world(*np.meshgrid(np.arange(80), np.arange(80))))
    assert inside.all()
    grey = ortho.astype(float).mean(-1)
    ref = truth[r, c].astype(float).mean(-1)
    corr = np.corrcoef(grey.ravel(), ref.ravel())[0, 1]
    assert corr > 0.5, corr
    for wrong in (ref[::-1], ref[:, ::-1], np.roll(ref, 8, axis=0)):
        assert np.corrcoef(grey.ravel(), wrong.ravel())[0, 1] < corr - 0.2
    dsm_truth_r = read_geotiff(tiny_town / "ortho/dsm.tif")
    dsm_truth, _ = dsm_truth_r.array, dsm_truth_r.grid
    assert np.nanmedian(np.abs(dsm - dsm_truth[r, c])) < np.nanmedian(np.abs(dsm - dsm_truth[r, c][::-1]))


def test_ray_executor_matches_the_in_process_run(blocks, fitted, tmp_path):
    out, _ = fitted
    res = fit(blocks / "part", tmp_path / "ray", tiny_cfg(), executor="ray")
    assert_same_gaussians(res, out, tmp_path / "ray", tol("ray_vs_local"))


def assert_same_gaussians(res, ref_dir, other_dir, atol: float) -> None:
    """Both blocks fitted, in block order, with every parameter of ``ref_dir``'s within ``atol``."""
    assert [b.block_id for b in res.blocks] == ["block_0_0", "block_1_0"]
    for b in res.blocks:
        a = Gaussians.from_ply(ref_dir / b.block_id / "gaussians.ply")
        o = Gaussians.from_ply(other_dir / b.block_id / "gaussians.ply")
        assert b.status == "ok" and len(a) == len(o), b.block_id
        for n in PARAM_NAMES:
            assert torch.allclose(getattr(a, n), getattr(o, n), atol=atol), (b.block_id, n)


def test_blocks_in_worker_processes_match_the_in_process_run(blocks, fitted, tmp_path, monkeypatch):
    """``workers: 2``: both blocks at once in spawned processes of one thread each give the in-process fit's
    Gaussians (to float sums of another thread count) in block order, and the export's clouds too."""
    from gsrecon.core.io.clouds import read_cloud

    monkeypatch.setenv("GSRECON_NUM_THREADS", "2")
    out, _ = fitted
    res = fit(blocks / "part", tmp_path / "workers", tiny_cfg(workers=2))
    assert_same_gaussians(res, out, tmp_path / "workers", tol("workers_vs_local"))
    cfg = ExportConfig(downscale=4, passes=1)
    one = export_dense(out, tmp_path / "one.ply", cfg)
    two = export_dense(out, tmp_path / "two.ply", dataclasses.replace(cfg, workers=2))
    assert two.per_block == one.per_block and two.n_points == one.n_points > 1000
    a, b = read_cloud(tmp_path / "one.ply"), read_cloud(tmp_path / "two.ply")
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-3)
    with pytest.raises(ConfigError, match="fit.workers"):
        tiny_cfg(workers=0)
    with pytest.raises(ConfigError, match="export.workers"):
        ExportConfig(workers=0)


def test_cli_fit_export_and_errors(blocks, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["fit", str(blocks / "part"), "--out", str(out), "--block", "block_1_0", "--quality", "draft",
               "--set", "iterations=6", "--set", "downscale=4", "--set", "checkpoint_every=3", "-q"])
    assert rc == 0 and "block_1_0" in capsys.readouterr().out
    info = json.loads((out / "fit.json").read_text())
    assert [b["block_id"] for b in info["blocks"]] == ["block_1_0"] and info["config"]["iterations"] == 6
    assert main(["export", str(out), "--out", str(tmp_path / "d.las"), "--set", "source=centres",
                 "--set", "min_opacity=0.05", "--set", "max_scale_m=10", "-q"]) == 0
    assert (tmp_path / "d.las").exists()
    assert main(["fit", str(blocks / "part"), "--out", str(tmp_path / "x"), "--block", "block_9_9", "-q"]) == 2
    assert "no block 'block_9_9'" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "missing.json"), "--out", str(tmp_path / "y"), "-q"]) == 2
    assert main(["export", str(tmp_path / "nofit"), "--out", str(tmp_path / "z.ply"), "-q"]) == 2
    assert not (tmp_path / "z.ply").exists()


def test_fit_refuses_a_blocks_file_without_usable_blocks(blocks, tmp_path):
    data = json.loads((blocks / "part/blocks.json").read_text())
    for b in data["blocks"]:
        b["status"] = "too few images (1 < 3)"
    (tmp_path / "blocks.json").write_text(json.dumps(data))
    with pytest.raises(InputDataError, match="no usable block"):
        fit(tmp_path / "blocks.json", tmp_path / "out", tiny_cfg())


def test_export_renders_depth_maps_twice_as_fine_as_trained_by_default(fitted):
    from gsrecon.splat.artifacts import read_fit
    from gsrecon.splat.export import block_views

    out, _ = fitted
    info = read_fit(out)
    b = info["blocks"][0]
    trained = block_views(info, b, 4)                       # tiny_cfg trains at 1/4
    auto = block_views(info, b)
    assert [v.name for v in auto] == [v.name for v in trained]
    assert auto[0].width == 2 * trained[0].width and torch.allclose(auto[0].K[:2], 2 * trained[0].K[:2])


def test_depth_export_is_multi_view_consistent_and_beats_the_centres(fitted, tiny_town, tmp_path):
    from gsrecon.eval.cloud import cloud_metrics

    out, _ = fitted
    gt = read_ply(tiny_town / "gt/surface.ply").xyz
    centres = export_dense(out, tmp_path / "c.ply", ExportConfig(source="centres", min_opacity=0.1, max_scale_m=5.0))
    # at the training resolution (the default renders twice as fine: slower, same rules), one propagation pass
    # (the default's three refine the same maps): the three differ only in the consistency check
    depth = export_dense(out, tmp_path / "d.ply", ExportConfig(source="depth", downscale=4, passes=1))
    strict = export_dense(out, tmp_path / "s.ply", ExportConfig(source="depth", downscale=4, passes=1, min_views=2))
    loose = export_dense(out, tmp_path / "l.ply", ExportConfig(source="depth", downscale=4, passes=1,
                                                               consistency_rel=0.05))
    assert loose.n_points > depth.n_points > strict.n_points > 1000     # the consistency check removes points
    # scored against two source views instead of four, both must agree: fewer pixels propagate to valid depths
    two = export_dense(out, tmp_path / "two.ply", ExportConfig(source="depth", downscale=4, passes=1, n_sources=2))
    assert 0 < two.n_points < depth.n_points
    with pytest.raises(ConfigError, match="export.min_consistent"):
        ExportConfig(n_sources=1)
    assert centres.n_points > 0
    mc = cloud_metrics(read_ply(tmp_path / "c.ply").xyz, gt, (0.5,))
    md = cloud_metrics(read_ply(tmp_path / "d.ply").xyz, gt, (0.5,))
    print("centres", mc.accuracy_median_m, mc.fscore, "depth", md.accuracy_median_m, md.fscore)
    assert md.accuracy_median_m < mc.accuracy_median_m and md.fscore[0.5] > mc.fscore[0.5]
    cloud = read_ply(tmp_path / "d.ply")
    assert cloud.fields["rgb"].dtype == np.uint8 and np.allclose(np.linalg.norm(cloud.fields["normals"], axis=1), 1,
                                                                 atol=1e-3)


def test_a_block_whose_depth_is_rough_is_warned_of_by_name(fitted, tmp_path, caplog):
    """The export counts the rendered pixels its propagation confirms, per block. A copy of the fit whose
    first block's Gaussians are shaken up and down (the colours still render, no one surface does) has few
    of them confirmed, and that block, only that one, is named in a warning with what to do."""
    import logging
    import shutil

    from gsrecon.splat.artifacts import read_fit
    from gsrecon.splat.export import MIN_CONFIRMED

    out, _ = fitted
    cfg = ExportConfig(downscale=4, passes=1)
    good = export_dense(out, tmp_path / "good.ply", cfg)
    assert set(good.confirmed) == {"block_0_0", "block_1_0"}
    assert min(good.confirmed.values()) >= MIN_CONFIRMED
    rough = tmp_path / "rough"
    shutil.copytree(out, rough)
    b = read_fit(rough)["blocks"][0]
    origin = np.asarray(b["origin"])
    g = Gaussians.from_ply(rough / b["gaussians"], origin=origin)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        g.means[:, 2] += 20.0 * torch.randn(len(g), generator=gen)
    g.to_ply(rough / b["gaussians"], origin=origin)
    with caplog.at_level(logging.WARNING, logger="gsrecon.splat.export"):
        res = export_dense(rough, tmp_path / "rough.ply", cfg)
    assert res.confirmed["block_0_0"] < MIN_CONFIRMED <= res.confirmed["block_1_0"]
    assert res.per_block["block_0_0"] < 0.5 * good.per_block["block_0_0"]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "block_0_0" in warned[0] and "--restart" in warned[0]


def test_depth_export_searches_each_block_near_its_box_and_keeps_its_points(fitted, tiny_town, tmp_path,
                                                                              monkeypatch):
    """``crop_margin_m``: each block's depth maps are propagated only where the rendered surface lies near
    the block's crop box; the export over every pixel (``crop_margin_m: null``) is the reference."""
    from gsrecon.eval.cloud import cloud_metrics
    from gsrecon.splat.propagation import _Scorer

    out, _ = fitted
    gt = read_ply(tiny_town / "gt/surface.ply").xyz
    scored = []
    costs = _Scorer.costs
    monkeypatch.setattr(_Scorer, "costs", lambda self, pix, *a: scored.append(len(pix)) or costs(self, pix, *a))
    runs = {}
    for margin in (None, 2.0):
        scored.clear()
        res = export_dense(out, tmp_path / f"{margin}.ply", ExportConfig(downscale=4, passes=1, crop_margin_m=margin))
        m = cloud_metrics(read_ply(tmp_path / f"{margin}.ply").xyz, gt, (0.2, 0.5))
        runs[margin] = (sum(scored), res.n_points, m)
    (n_all, pts_all, m_all), (n_box, pts_box, m_box) = runs[None], runs[2.0]
    assert n_box < 0.8 * n_all                            # two blocks: each view searched about once
    assert pts_box >= 0.98 * pts_all
    assert m_box.fscore[0.5] >= m_all.fscore[0.5] - 0.005 and m_box.accuracy_mean_m <= m_all.accuracy_mean_m + 0.005
    assert m_box.completeness_mean_m <= m_all.completeness_mean_m + 0.005
    with pytest.raises(ConfigError, match="crop_margin_m"):
        ExportConfig(crop_margin_m=-1.0)


def test_sources_covering_the_view_with_the_best_two_keep_more_of_the_surface(fitted, tiny_town, tmp_path):
    """The default sources (chosen by the surface they see twice, a plane scored by its best two of four) against
    the nearest three camera centres with the mean over the three."""
    from gsrecon.eval.cloud import cloud_metrics

    out, _ = fitted
    gt = read_ply(tiny_town / "gt/surface.ply").xyz
    m = {}
    for name, cfg in {"nearest": ExportConfig(downscale=4, passes=1, sources="nearest", n_sources=3, cost_sources=0),
                      "covering": ExportConfig(downscale=4, passes=1, sources="covering", n_sources=4, cost_sources=2)}.items():
        export_dense(out, tmp_path / f"{name}.ply", cfg)
        m[name] = cloud_metrics(read_ply(tmp_path / f"{name}.ply").xyz, gt, (0.5,))
    near, cover = m["nearest"], m["covering"]
    print("recall", near.recall[0.5], cover.recall[0.5], "precision", near.precision[0.5], cover.precision[0.5])
    assert cover.recall[0.5] > near.recall[0.5] and cover.fscore[0.5] > near.fscore[0.5]
