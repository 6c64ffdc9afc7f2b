"""Tree segmentation on a user's data: labels from masks, polygons and classified lidar, the real-data
DataModule (nodata, block split, real/synthetic mix, fine-tuning), GSD-aware and band-checked inference,
and the bad inputs each refused with a clear error and nothing written."""

import json

import numpy as np
import pytest
import torch

from gsrecon.core.crs import parse_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.rasters import write_geotiff, write_image
from gsrecon.seg import UNet, UNetConfig
from gsrecon.seg.data import LabelledImage, load_pair, photometric_real, split_tiles

SWISS = parse_crs("EPSG:2056", "test")
UTM = parse_crs("EPSG:32632", "test")
GRID = RasterGrid(x0=2600000.0, y0=1200064.0, gsd_m=0.5, width=96, height=128)


def _ortho(tmp_path, bands=3, grid=GRID, crs=SWISS, name="ortho.tif", seed=0):
    img = (np.random.default_rng(seed).random((grid.height, grid.width, bands)) * 255).astype(np.uint8)
    write_geotiff(tmp_path / name, img, grid, crs=crs)
    return tmp_path / name


def _square_mask(grid=GRID):
    m = np.zeros((grid.height, grid.width), np.uint8)
    m[20:60, 10:50] = 1
    return m


def _geojson(path, crs_name, ring):
    path.write_text(json.dumps({"type": "FeatureCollection",
                                "crs": {"type": "name", "properties": {"name": crs_name}},
                                "features": [{"type": "Feature", "properties": {},
                                              "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    return path


def test_mask_polygon_and_png_labels_agree(tmp_path):
    ortho = _ortho(tmp_path)
    write_geotiff(tmp_path / "mask.tif", _square_mask() * 255, GRID, crs=SWISS)
    write_image(tmp_path / "mask.png", _square_mask() * 255)
    # the square's outline in map coordinates: columns 10..50, rows 20..60
    x0, y0, g = GRID.x0, GRID.y0, GRID.gsd_m
    ring = [[x0 + 10 * g, y0 - 20 * g], [x0 + 50 * g, y0 - 20 * g], [x0 + 50 * g, y0 - 60 * g],
            [x0 + 10 * g, y0 - 60 * g], [x0 + 10 * g, y0 - 20 * g]]
    poly = _geojson(tmp_path / "crowns.geojson", "urn:ogc:def:crs:EPSG::2056", ring)
    masks = [load_pair(ortho, p).mask for p in (tmp_path / "mask.tif", tmp_path / "mask.png", poly)]
    for m in masks:
        np.testing.assert_array_equal(m, _square_mask())
    im = load_pair(ortho, tmp_path / "mask.tif")
    assert im.gsd_m == 0.5 and im.image.shape == (128, 96, 3)


def test_bad_labels_are_refused_with_the_reason(tmp_path):
    ortho = _ortho(tmp_path)
    other = RasterGrid(x0=GRID.x0 + 1.0, y0=GRID.y0, gsd_m=0.5, width=96, height=128)
    write_geotiff(tmp_path / "shifted.tif", _square_mask(), other, crs=SWISS)
    with pytest.raises(InputDataError, match=r"shifted.tif: the label's grid .* is not ortho.tif's"):
        load_pair(ortho, tmp_path / "shifted.tif")
    write_geotiff(tmp_path / "utm.tif", _square_mask(), GRID, crs=UTM)
    with pytest.raises(InputDataError, match=r"utm.tif: the label is in .*32632.*, ortho.tif in .*2056"):
        load_pair(ortho, tmp_path / "utm.tif")
    ring = [[500000, 5200000], [500020, 5200000], [500020, 5200020], [500000, 5200000]]
    poly = _geojson(tmp_path / "utm.geojson", "urn:ogc:def:crs:EPSG::32632", ring)
    with pytest.raises(InputDataError, match=r"utm.geojson: the polygons are in .*32632.*reproject"):
        load_pair(ortho, poly)
    four = _ortho(tmp_path, bands=4, name="rgbn.tif")
    write_geotiff(tmp_path / "mask.tif", _square_mask(), GRID, crs=SWISS)
    with pytest.raises(InputDataError, match=r"rgbn.tif: the orthophoto has 4 bands .*--bands"):
        load_pair(four, tmp_path / "mask.tif")
    assert load_pair(four, tmp_path / "mask.tif", bands=(1, 2, 3)).image.shape == (128, 96, 3)
    (tmp_path / "labels.txt").write_text("1 2 3")
    with pytest.raises(InputDataError, match="labels.txt: unknown label kind '.txt'"):
        load_pair(ortho, tmp_path / "labels.txt")


def test_an_empty_label_set_is_refused(tmp_path):
    from gsrecon.seg.lightning import TreeSegDataModule

    with pytest.raises(InputDataError, match="empty label set"):
        TreeSegDataModule(roots=[], pairs=[], tile_px=32).setup()
    ortho = _ortho(tmp_path)
    write_geotiff(tmp_path / "none.tif", np.zeros((128, 96), np.uint8), GRID, crs=SWISS)
    with pytest.raises(InputDataError, match="no label marks a single tree pixel"):
        TreeSegDataModule(pairs=[{"image": str(ortho), "label": str(tmp_path / "none.tif")}], tile_px=32).setup()


def _synthetic_canopy(seed: int, gsd: float):
    from gsrecon.synth import preset, sensors
    from gsrecon.synth.render import Renderer
    from gsrecon.synth.scene import CROWN, TRUNK, build_scene

    cfg = preset("tiny", seed=seed)
    sc = build_scene(cfg)
    r = Renderer(sc)
    als = sensors.simulate_als(sc, r, np.random.default_rng([cfg.seed, 2]))
    grid = RasterGrid.covering(*sc.bounds, gsd)
    _, _, sem = r.render_ortho(grid, float(sc.vertices[:, 2].max()) + 10)
    return als, grid, np.isin(sem, [CROWN, TRUNK])


@pytest.mark.parametrize("seed", [3, 4])
def test_canopy_labels_from_lidar_match_the_true_tree_mask(seed):
    """The synthetic town's ALS, classified (its classes come from the scene), rasterised on a 0.3 m grid:
    Dice >= 0.90 against the rendered tree mask. (The point rule without classes is scored on real lidar in
    tools/bench_treeseg_real.py: the synthetic returns are not realistic enough for it.)"""
    from gsrecon.eval.masks import mask_metrics
    from gsrecon.geom.canopy import CanopyConfig, canopy_mask

    als, grid, truth = _synthetic_canopy(seed, 0.3)
    c = canopy_mask(als, grid, CanopyConfig(classes="use"))
    assert c.info["classes"]["used"] and c.valid.mean() > 0.95
    assert mask_metrics(c.mask[c.valid], truth[c.valid])["dice"] >= 0.90


def test_canopy_labels_through_a_pair_and_refusals(tmp_path):
    from gsrecon.core.io.clouds import PointCloud, write_las
    from gsrecon.geom.canopy import canopy_labels

    als, grid, truth = _synthetic_canopy(3, 0.3)
    write_las(tmp_path / "als.las", PointCloud(als.xyz, als.fields, crs=SWISS))
    img = np.zeros((grid.height, grid.width, 3), np.uint8)
    write_geotiff(tmp_path / "o.tif", img, grid, crs=SWISS)
    with pytest.raises(InputDataError, match="made by gsrecon's entry points"):
        load_pair(tmp_path / "o.tif", tmp_path / "als.las")
    im = load_pair(tmp_path / "o.tif", tmp_path / "als.las", point_labeller=canopy_labels)
    assert im.mask.sum() > 0.5 * truth.sum()
    write_geotiff(tmp_path / "o_utm.tif", img, grid, crs=UTM)
    with pytest.raises(InputDataError, match=r"als.las: the cloud is in .*2056.*the orthophoto in .*32632"):
        canopy_labels(tmp_path / "als.las", grid, UTM)
    far = RasterGrid(x0=grid.x0 + 5000, y0=grid.y0, gsd_m=0.3, width=10, height=10)
    with pytest.raises(InputDataError, match="does not cover the orthophoto's area"):
        canopy_labels(tmp_path / "als.las", far, SWISS)


def test_block_split_never_shares_pixels_and_validates_where_trees_are():
    H, W = 300, 520
    mask = np.zeros((H, W), np.uint8)
    mask[:, :260] = 1
    valid = np.ones((H, W), bool)
    valid[:, 450:] = False                      # an unlabelled strip (water)
    im = LabelledImage("x", np.zeros((H, W, 3), np.uint8), mask, valid)
    train, val = split_tiles([im], 64, 32, 0.25, "blocks", 128)
    assert train and val
    used = np.zeros((H, W), np.int8)
    for _, x, y in train:
        used[y:y + 64, x:x + 64] |= 1
    for _, x, y in val:
        used[y:y + 64, x:x + 64] |= 2
    assert not (used == 3).any()
    assert all(valid[y:y + 64, x:x + 64].mean() >= 0.1 for _, x, y in train + val)
    assert any(mask[y:y + 64, x:x + 64].any() for _, x, y in val)
    pseudo = LabelledImage("p", np.zeros((H, W, 3), np.uint8), mask, None, train_only=True)
    train2, val2 = split_tiles([im, pseudo], 64, 32, 0.25, "blocks", 128)
    from gsrecon.seg.data import tile_origins

    assert all(k == 0 for k, _, _ in val2)                     # never validation, all of it training
    assert sorted((x, y) for k, x, y in train2 if k == 1) == sorted(tile_origins(W, H, 64, 32, 0, W))
    assert sorted(t for t in val2) == sorted(val)        # the pseudo-labelled image changes no validation


def test_real_photometric_augmentation_is_seeded_and_in_range():
    img = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    a = photometric_real(img, np.random.default_rng(5))
    b = photometric_real(img, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1 and np.abs(a - img).mean() > 1e-3


def test_mixed_data_module_fine_tunes_and_logs_both_validations(tiny_town, tmp_path):
    import lightning as L

    from gsrecon.seg.export import ModelMeta, load_checkpoint, save_weights
    from gsrecon.seg.lightning import TreeSegDataModule, TreeSegModule

    # a "real" pair: the tiny town's orthophoto at its GSD with its true mask, as a user's GeoTIFF pair
    from gsrecon.core.io.rasters import read_geotiff
    from gsrecon.seg.data import load_mask

    o = read_geotiff(tiny_town / "ortho" / "ortho.tif")
    write_geotiff(tmp_path / "o.tif", o.array, o.grid, crs=SWISS)
    write_geotiff(tmp_path / "m.tif", load_mask(tiny_town / "ortho" / "trees.png"), o.grid, crs=SWISS)
    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3))
    net.meta = ModelMeta(gsd_m=0.3)
    save_weights(net, tmp_path / "start.pt")
    model = TreeSegModule(base_channels=8, depth=3, gsd_m=0.3, init_from=str(tmp_path / "start.pt"))
    for a, b in zip(model.net.state_dict().values(), net.state_dict().values()):
        torch.testing.assert_close(a, b)
    with pytest.raises(InputDataError, match="is not this one"):
        TreeSegModule(base_channels=16, depth=3, init_from=str(tmp_path / "start.pt"))
    dm = TreeSegDataModule(roots=[str(tiny_town)], pairs=[{"image": str(tmp_path / "o.tif"),
                                                           "label": str(tmp_path / "m.tif")}],
                           tile_px=32, stride_px=32, val_fraction=0.25, batch_size=8, gsd_m=0.3, split="blocks",
                           block_px=64, real_fraction=0.75, epoch_tiles=64, photometric="real")
    dm.setup()
    assert len(dm.val_sets) == 2
    drawn = list(iter(dm.train_dataloader().sampler))
    real = np.mean([dm.train_set.tiles[i][0] == 0 for i in drawn])
    assert 0.6 < real < 0.9
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, default_root_dir=str(tmp_path), limit_train_batches=2)
    trainer.fit(model, dm)
    assert {"val/dice", "val_synth/dice", "val/pr_auc"} <= set(trainer.callback_metrics)
    ck = tmp_path / "after.ckpt"
    trainer.save_checkpoint(ck)
    assert load_checkpoint(ck).meta.gsd_m == 0.3


def test_onnx_records_the_gsd_and_segment_resamples_to_it(tmp_path):
    from gsrecon.seg.export import ModelMeta, export_onnx, read_onnx_meta
    from gsrecon.seg.infer import _Runner, predict
    from gsrecon.seg.config import SegmentConfig

    import cv2

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    net.meta = ModelMeta(gsd_m=0.2)
    export_onnx(net, tmp_path / "m.onnx")
    assert read_onnx_meta(tmp_path / "m.onnx") == ModelMeta(gsd_m=0.2)
    runner = _Runner(tmp_path / "m.onnx")
    img = (np.random.default_rng(0).random((128, 128, 3)) * 255).astype(np.uint8)
    cfg = SegmentConfig(tile_px=64, overlap_px=0)
    got = predict(img, runner, cfg, gsd_m=0.1)       # one tile of 128 px at 0.1 m = 64 model px at 0.2 m
    small = cv2.resize(img.astype(np.float32) / 255.0, (64, 64), interpolation=cv2.INTER_AREA)
    p = runner(np.ascontiguousarray(small.transpose(2, 0, 1)[None]))[0]
    want = cv2.resize(p, (128, 128), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(got, want, atol=1e-5)
    same = predict(img, runner, cfg, gsd_m=0.205)    # within 5 %: not resampled
    np.testing.assert_allclose(same, predict(img, runner, cfg), atol=1e-6)


def test_segment_refuses_other_band_counts_and_writes_nothing(tmp_path, capsys):
    from gsrecon.cli import main

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    torch.save({"config": {"base_channels": 8, "depth": 3}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    rgba = _ortho(tmp_path, bands=4, name="rgba.tif")
    out = tmp_path / "out" / "mask.tif"
    assert main(["segment", str(rgba), "--model", str(tmp_path / "m.pt"), "--out", str(out), "-q"]) == 2
    assert "rgba.tif: the orthophoto has 4 bands (RGBA or RGB + near-infrared)" in capsys.readouterr().err
    assert not out.exists()
    assert main(["segment", str(rgba), "--model", str(tmp_path / "m.pt"), "--out", str(out), "--bands", "1,2,3",
                 "--set", "tile_px=64", "-q"]) == 0
    assert out.exists()


def test_orthophotos_of_more_than_8_bits_are_read_by_their_own_levels(tmp_path, capsys):
    """A 12-bit-in-uint16 and a float orthophoto (with NaN nodata) segment as the 8-bit image their own
    0.5-99.5 % levels make, with a warning naming the levels; ``rescale: never`` refuses them, writing nothing."""
    from gsrecon.cli import main
    from gsrecon.core.io.rasters import read_geotiff
    from gsrecon.seg.data import eight_bit_levels, to_eight_bit

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    torch.save({"config": {"base_channels": 8, "depth": 3}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    rng = np.random.default_rng(3)
    raw = rng.normal(1800, 500, (GRID.height, GRID.width, 3)).clip(0, 4095)
    raw[:4, :4] = 4095                                     # saturated specks beyond the upper level
    lv = eight_bit_levels(raw)
    np.testing.assert_allclose(lv, np.percentile(raw.reshape(-1, 3), [0.5, 99.5], axis=0).T)
    eight = to_eight_bit(raw, lv)
    assert eight.dtype == np.uint8 and eight[:4, :4].min() == 255 and eight.min() == 0
    flt = (raw / 4095).astype(np.float32)
    flt[100:, :20] = np.nan                                 # nodata as NaN: outside the levels, invalid
    files = {"u16.tif": raw.astype(np.uint16), "f32.tif": flt, "u8.tif": eight}
    for name, a in files.items():
        write_geotiff(tmp_path / name, a, GRID, crs=SWISS)
    masks, err = {}, {}
    for name in files:
        out = tmp_path / f"mask_{name}"
        assert main(["segment", str(tmp_path / name), "--model", str(tmp_path / "m.pt"), "--out", str(out),
                     "--set", "tile_px=64", "--set", "output=probability", "-q"]) == 0
        masks[name], err[name] = read_geotiff(out).array, capsys.readouterr().err
    assert "u16.tif: a uint16 orthophoto, read as 8-bit RGB by its own levels" in err["u16.tif"]
    assert "f32.tif: a float32 orthophoto" in err["f32.tif"] and "own levels" not in err["u8.tif"]
    np.testing.assert_allclose(masks["u16.tif"], masks["u8.tif"], atol=0.02)   # uint16 rounding of the levels
    ok = np.isfinite(masks["f32.tif"])
    assert not ok[100:, :20].any() and ok[:100].all()
    # the float file's levels come from its valid pixels only: the same image there
    lv_f = eight_bit_levels(flt, np.isfinite(flt).all(axis=2))
    want = to_eight_bit(flt, lv_f)
    write_geotiff(tmp_path / "f_as_u8.tif", want, GRID, crs=SWISS)
    assert main(["segment", str(tmp_path / "f_as_u8.tif"), "--model", str(tmp_path / "m.pt"), "--out",
                 str(tmp_path / "mask_f_as_u8.tif"), "--set", "tile_px=64", "--set", "output=probability", "-q"]) == 0
    np.testing.assert_allclose(masks["f32.tif"][:100, 20:], read_geotiff(tmp_path / "mask_f_as_u8.tif").array[:100, 20:],
                               atol=1e-5)
    out = tmp_path / "never.tif"
    capsys.readouterr()
    assert main(["segment", str(tmp_path / "u16.tif"), "--model", str(tmp_path / "m.pt"), "--out", str(out),
                 "--set", "rescale=never", "-q"]) == 2
    assert "u16.tif: the model reads 8-bit RGB, the orthophoto is uint16" in capsys.readouterr().err
    assert not out.exists()


def test_runs_on_a_users_data_default_to_the_real_model(tmp_path):
    import pathlib

    from gsrecon.pipeline.run import DEFAULT_SEGMENT_MODEL, REAL_SEGMENT_MODEL, load_run_config
    from gsrecon.seg.export import read_onnx_meta

    ortho = _ortho(tmp_path)
    assert load_run_config(None).segment_model == DEFAULT_SEGMENT_MODEL
    assert load_run_config(None, {"input": {"ortho": str(ortho)}}).segment_model == REAL_SEGMENT_MODEL
    root = pathlib.Path(__file__).resolve().parents[1]
    assert read_onnx_meta(root / REAL_SEGMENT_MODEL).gsd_m == 0.5
    assert read_onnx_meta(root / DEFAULT_SEGMENT_MODEL).gsd_m == 0.1


def test_training_on_bad_labels_is_one_error_line_and_writes_nothing(tmp_path, capsys):
    from gsrecon.cli import main

    ortho = _ortho(tmp_path)
    write_geotiff(tmp_path / "utm.tif", _square_mask(), GRID, crs=UTM)
    cfg = tmp_path / "bad.yaml"
    run = tmp_path / "run"
    cfg.write_text(json.dumps({"trainer": {"max_epochs": 1, "accelerator": "cpu", "default_root_dir": str(run)},
                               "data": {"pairs": [{"image": str(ortho), "label": str(tmp_path / "utm.tif")}],
                                        "tile_px": 32}}))
    assert main(["train-treeseg", "fit", "--config", str(cfg)]) == 2
    assert "utm.tif: the label is in" in capsys.readouterr().err
    assert not run.exists()


def test_canopy_command_writes_labels_the_data_module_reads(tiny_town, tmp_path, capsys):
    from gsrecon.cli import main
    from gsrecon.core.io.rasters import read_geotiff
    from gsrecon.seg.data import load_mask

    out = tmp_path / "canopy"
    ortho = tiny_town / "ortho" / "ortho.tif"
    assert main(["canopy", str(tiny_town / "lidar" / "als.las"), "--ortho", str(ortho), "--out", str(out),
                 "-q"]) == 0
    lab = read_geotiff(out / "canopy.tif")
    assert set(np.unique(lab.array)) <= {0, 1, 255} and lab.nodata == 255
    im = load_pair(ortho, out / "canopy.tif")
    truth = load_mask(tiny_town / "ortho" / "trees.png").astype(bool)
    v = im.valid if im.valid is not None else np.ones(truth.shape, bool)
    tp = (im.mask.astype(bool) & truth & v).sum()
    assert 2 * tp / (im.mask[v].sum() + truth[v].sum()) >= 0.90       # issue #22: labels from lidar, Dice >= 0.90
    assert main(["canopy", str(tmp_path / "none.las"), "--ortho", str(ortho), "--out", str(tmp_path / "x"),
                 "-q"]) == 2
    assert "none.las" in capsys.readouterr().err and not (tmp_path / "x").exists()
