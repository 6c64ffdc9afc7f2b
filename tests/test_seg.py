"""Tree segmentation: model shapes, the loss, training steps, ONNX parity, tiling seams, bad data."""

import copy

import numpy as np
import pytest
import torch

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.rasters import write_image
from gsrecon.seg import UNet, UNetConfig, soft_dice_loss
from gsrecon.seg.data import load_pair, split_tiles, discover
from gsrecon.seg.model import count_flops, count_parameters
from tolerances import tol


@pytest.mark.parametrize("cfg", [UNetConfig(base_channels=8, depth=3), UNetConfig.plain(base_channels=8, depth=3)])
def test_shapes(cfg):
    net = UNet(cfg).eval()
    for h, w in ((32, 32), (64, 96), (8, 16)):
        assert net(torch.rand(2, 3, h, w)).shape == (2, 1, h, w)


def test_enhanced_is_cheaper_than_plain():
    e, p = UNet(UNetConfig()), UNet(UNetConfig.plain())
    assert count_parameters(e) < 0.3 * count_parameters(p)
    assert count_flops(e, 256, 256) < 0.4 * count_flops(p, 256, 256)


def test_layer_norm_normalises_channels_per_pixel():
    from gsrecon.seg.model import ChannelLayerNorm

    x = torch.randn(2, 5, 4, 3) * 3 + 1
    y = ChannelLayerNorm(5)(x)
    torch.testing.assert_close(y.mean(dim=1), torch.zeros(2, 4, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.var(dim=1, unbiased=False), torch.ones(2, 4, 3), atol=1e-3, rtol=0)
    ref = torch.nn.functional.layer_norm(x.permute(0, 2, 3, 1), (5,)).permute(0, 3, 1, 2)
    torch.testing.assert_close(y, ref, atol=1e-5, rtol=0)


def test_merge_before_upsampling_equals_the_literal_concatenation():
    from gsrecon.seg.model import up_and_reduce, up_and_reduce_reference

    g = torch.Generator().manual_seed(0)
    x, skip = torch.randn(2, 12, 5, 7, generator=g), torch.randn(2, 6, 10, 14, generator=g)
    red = torch.nn.Conv2d(18, 6, 1, bias=False)
    torch.testing.assert_close(up_and_reduce(x, skip, red), up_and_reduce_reference(x, skip, red),
                               atol=tol("unet_merge"), rtol=0)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    img = torch.rand(2, 3, 48, 64, generator=g)
    with torch.no_grad():
        fast, ref = net(img), net.forward_with(img, up_and_reduce_reference)
    torch.testing.assert_close(fast, ref, atol=tol("unet_merge"), rtol=0)
    # the gradients reach both halves of every reduction: the coarse input's and the skip's
    net.train()
    net(img).sum().backward()
    for r in net.reduce:
        n_skip = r.out_channels
        assert r.weight.grad[:, :-n_skip].abs().sum() > 0 and r.weight.grad[:, -n_skip:].abs().sum() > 0


@pytest.mark.parametrize("separable", [True, False])
def test_folded_centring_computes_the_same_function(separable):
    from gsrecon.seg.model import CentredChannelLayerNorm, ChannelLayerNorm, fold_centring

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3, separable=separable)).eval()
    for m in net.modules():        # trained-looking norms: not the identity initialisation
        if isinstance(m, ChannelLayerNorm):
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    folded = fold_centring(net)
    assert not any(isinstance(m, ChannelLayerNorm) for m in folded.modules())
    assert sum(isinstance(m, CentredChannelLayerNorm) for m in folded.modules()) == 2 * (2 * 3 + 1)
    x = torch.rand(2, 3, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(folded(x), net(x), atol=tol("centring_fold"), rtol=0)
        ref = net(x)
    assert any(isinstance(m, ChannelLayerNorm) for m in net.modules())      # the original is left as it was
    with torch.no_grad():
        torch.testing.assert_close(net(x), ref, atol=0, rtol=0)


def test_centring_cannot_be_folded_into_a_convolution_with_a_bias():
    from gsrecon.seg.model import fold_centring

    net = UNet(UNetConfig(base_channels=8, depth=2))
    net.down[0][0][1] = torch.nn.Conv2d(3, 8, 1, bias=True)
    with pytest.raises(ValueError, match="bias-free"):
        fold_centring(net)


@pytest.mark.parametrize("separable", [True, False])
def test_folded_scale_computes_the_same_function(separable):
    """fold_scale moves each LayerNorm's scale (negative ones too) past its ReLU into the convolutions that
    read it: the same function, in float64 to float64 rounding and in float32 within the fold's tolerance."""
    from gsrecon.seg.model import ChannelLayerNorm, ShiftedChannelLayerNorm, fold_centring, fold_scale

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3, separable=separable)).eval()
    for m in net.modules():
        if isinstance(m, ChannelLayerNorm):
            m.weight.data.uniform_(0.3, 2.0).mul_(torch.where(torch.rand_like(m.weight) < 0.3, -1.0, 1.0))
            m.bias.data.uniform_(-0.5, 0.5)
    x = torch.rand(2, 3, 32, 48)
    centred = fold_centring(net)
    folded = fold_scale(centred)
    assert sum(isinstance(m, ShiftedChannelLayerNorm) for m in folded.modules()) == 2 * (2 * 3 + 1)
    with torch.no_grad():
        torch.testing.assert_close(folded(x), centred(x), atol=tol("scale_fold"), rtol=0)
        exact = fold_scale(fold_centring(copy.deepcopy(net).double()))
        torch.testing.assert_close(exact(x.double()), net.double()(x.double()), atol=tol("fold_float64"), rtol=0)


def test_scale_fold_needs_the_centring_folded_and_no_zero_scale():
    from gsrecon.seg.model import ChannelLayerNorm, fold_centring, fold_scale

    net = UNet(UNetConfig(base_channels=8, depth=2)).eval()
    with pytest.raises(ValueError, match="centring folded first"):
        fold_scale(net)
    next(m for m in net.modules() if isinstance(m, ChannelLayerNorm)).weight.data[3] = 0.0
    with pytest.raises(ValueError, match="zero scale"):
        fold_scale(fold_centring(net))
    with pytest.raises(ValueError, match="reduce_1x1"):
        fold_scale(UNet(UNetConfig(base_channels=8, depth=2, reduce_1x1=False)))


def test_dice_loss_cases():
    t = torch.zeros(1, 1, 8, 8)
    t[..., :4] = 1
    big = 30.0
    assert soft_dice_loss((t * 2 - 1) * big, t).item() == pytest.approx(0.0, abs=1e-6)       # perfect
    assert soft_dice_loss(torch.full_like(t, -big), torch.zeros_like(t)).item() == pytest.approx(0.0, abs=1e-6)
    assert soft_dice_loss((1 - 2 * t) * big, t).item() == pytest.approx(1.0, abs=0.05)       # disjoint


def test_bad_masks_and_sizes(tmp_path):
    img = np.zeros((20, 30, 3), np.uint8)
    write_image(tmp_path / "a.png", img)
    write_image(tmp_path / "m_small.png", np.zeros((20, 29), np.uint8))
    with pytest.raises(InputDataError, match="m_small.png: mask is 29x20 but a.png is 30x20"):
        load_pair(tmp_path / "a.png", tmp_path / "m_small.png")
    m = np.zeros((20, 30), np.uint8)
    m[0, 0] = 7
    write_image(tmp_path / "m_bad.png", m)
    with pytest.raises(InputDataError, match=r"m_bad.png: mask values must be \{0, 1\} or \{0, 255\}"):
        load_pair(tmp_path / "a.png", tmp_path / "m_bad.png")
    (tmp_path / "empty" / "images").mkdir(parents=True)
    (tmp_path / "empty" / "masks").mkdir()
    with pytest.raises(InputDataError, match="no images"):
        discover(tmp_path / "empty")


def test_area_split_never_shares_pixels():
    from gsrecon.seg.data import LabelledImage

    im = LabelledImage("x", np.zeros((300, 1000, 3), np.uint8), np.zeros((300, 1000), np.uint8))
    train, val = split_tiles([im], 128, 96, 0.25)
    assert train and val
    assert max(x + 128 for _, x, _ in train) <= 750 <= min(x for _, x, _ in val)


def tiny_data(tiny_town):
    return [str(tiny_town)]


def test_training_steps_reduce_the_loss(tiny_town, tmp_path):
    import lightning as L

    from gsrecon.seg.lightning import TreeSegDataModule, TreeSegModule

    L.seed_everything(0)
    dm = TreeSegDataModule(tiny_data(tiny_town), tile_px=64, stride_px=64, val_fraction=0.25, batch_size=8,
                           max_train_tiles=32)
    dm.setup()
    model = TreeSegModule(base_channels=8, depth=3, lr=1e-2)
    x, y = next(iter(dm.train_dataloader()))
    from gsrecon.seg.losses import dice_bce_loss

    with torch.no_grad():
        before = dice_bce_loss(model(x), y[:, :1]).item()
    trainer = L.Trainer(max_epochs=8, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, default_root_dir=str(tmp_path))
    trainer.fit(model, dm)
    with torch.no_grad():
        after = dice_bce_loss(model.eval()(x), y[:, :1]).item()
    assert after < before * 0.9, (before, after)
    assert "val/dice" in trainer.callback_metrics and "val/pr_auc" in trainer.callback_metrics


def test_onnx_export_parity(tmp_path):
    from gsrecon.seg.export import export_onnx
    from gsrecon.seg.infer import _Runner, predict
    from gsrecon.seg.config import SegmentConfig

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    worst = export_onnx(net, tmp_path / "m.onnx")
    assert worst <= tol("onnx_vs_torch")
    torch.save({"config": {"base_channels": 8, "depth": 3}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    img = (np.random.default_rng(0).random((200, 232, 3)) * 255).astype(np.uint8)
    cfg = SegmentConfig(tile_px=96, overlap_px=32, batch_size=3)
    p_onnx = predict(img, _Runner(tmp_path / "m.onnx"), cfg)
    p_torch = predict(img, _Runner(tmp_path / "m.pt"), cfg)
    np.testing.assert_allclose(p_onnx, p_torch, atol=tol("onnx_vs_torch"))
    assert p_torch.shape == img.shape[:2]


def test_onnx_runs_each_input_shape_in_a_session_of_its_own(tmp_path):
    """A shape that comes PROMOTE_AFTER times gets an ONNX Runtime session with the model's free dimensions
    fixed to it (faster: docs/benchmarks.md): the probabilities of the session with free dimensions, within
    float32 rounding; at most MAX_SESSIONS such shapes kept, the least recently used dropped."""
    from gsrecon.seg.export import export_onnx
    from gsrecon.seg.infer import _Runner

    torch.manual_seed(0)
    export_onnx(UNet(UNetConfig(base_channels=8, depth=3)).eval(), tmp_path / "m.onnx")
    runner = _Runner(tmp_path / "m.onnx")
    rng = np.random.default_rng(0)
    shapes = [(3, 3, 64, 64), (1, 3, 64, 64), (2, 3, 96, 64), (1, 3, 64, 64), (2, 3, 32, 48), (1, 3, 48, 32)]
    for shape in shapes:
        x = rng.random(shape, dtype=np.float32)
        free = 1.0 / (1.0 + np.exp(-runner.sess.run(None, {"image": x})[0][:, 0]))
        promoted = shape in runner.sessions          # the repeated shape, on its second turn
        for call in range(1, runner.PROMOTE_AFTER + 1):
            np.testing.assert_allclose(runner(x), free, atol=tol("onnx_fixed_shapes"), rtol=0)
            assert (shape in runner.sessions) == (promoted or call >= runner.PROMOTE_AFTER)
    assert list(runner.sessions) == [(2, 3, 96, 64), (1, 3, 64, 64), (2, 3, 32, 48), (1, 3, 48, 32)]
    assert len(runner.sessions) == runner.MAX_SESSIONS
    with pytest.raises(Exception, match="(?i)dimension|shape"):      # a fixed session refuses another shape
        runner.sessions[(1, 3, 48, 32)].run(None, {"image": rng.random((1, 3, 64, 32), dtype=np.float32)})


def test_tiled_prediction_equals_whole_image_away_from_borders(tmp_path):
    """With a network of small receptive field (depth 1: radius about 10 px), every pixel that lies
    at least ``margin`` px inside every tile covering it, and inside the image, gets exactly the value
    of the whole-image prediction: blending adds no seams."""
    from gsrecon.seg.infer import _Runner, predict
    from gsrecon.seg.config import SegmentConfig

    torch.manual_seed(0)
    net = UNet(UNetConfig(base_channels=8, depth=1)).eval()
    torch.save({"config": {"base_channels": 8, "depth": 1}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    img = (np.random.default_rng(1).random((200, 232, 3)) * 255).astype(np.uint8)
    t, o, margin = 96, 48, 16
    tiled = predict(img, _Runner(tmp_path / "m.pt"), SegmentConfig(tile_px=t, overlap_px=o, batch_size=4))
    with torch.no_grad():
        x = torch.from_numpy(img.astype(np.float32).transpose(2, 0, 1)[None] / 255.0)
        whole = torch.sigmoid(net(x))[0, 0].numpy()

    def ok_1d(n):
        step = t - o
        starts = range(0, max(n - t, 0) + step, step)
        good = np.ones(n, bool)
        for i in range(n):
            offs = [i - s0 for s0 in starts if 0 <= i - s0 < t]
            good[i] = all(margin <= d < t - margin for d in offs) and margin <= i < n - margin
        return good

    mask = ok_1d(img.shape[0])[:, None] & ok_1d(img.shape[1])[None, :]
    assert mask.mean() > 0.1
    np.testing.assert_allclose(tiled[mask], whole[mask], atol=tol("tiled_vs_whole"))
    assert np.abs(tiled - whole).max() > 1e-4  # near tile borders they do differ: the test can fail


def test_export_refuses_a_bad_model(tmp_path, monkeypatch):
    from gsrecon.seg import export as ex

    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    monkeypatch.setattr(ex, "PARITY_ATOL", -1.0)  # any difference now fails
    with pytest.raises(ex.ExportError, match="not written"):
        ex.export_onnx(net, tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists()


def test_cli_export_and_segment_keep_georeferencing(tiny_town, tmp_path, capsys):
    from gsrecon.cli import main
    from gsrecon.core.io.rasters import read_geotiff, read_image

    torch.manual_seed(1)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    torch.save({"config": {"base_channels": 8, "depth": 3}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    assert main(["export-onnx", str(tmp_path / "m.pt"), "--out", str(tmp_path / "m.onnx"), "-q"]) == 0
    assert "max |diff|" in capsys.readouterr().out
    ortho = tiny_town / "ortho" / "ortho.tif"
    assert main(["segment", str(ortho), "--model", str(tmp_path / "m.onnx"), "--out", str(tmp_path / "mask.tif"),
                 "--set", "tile_px=128", "--set", "overlap_px=32", "-q"]) == 0
    mask_r = read_geotiff(tmp_path / "mask.tif")
    mask, grid = mask_r.array, mask_r.grid
    img_r = read_geotiff(ortho)
    img, grid_in = img_r.array, img_r.grid
    assert grid == grid_in and mask.shape == img.shape[:2] and set(np.unique(mask)) <= {0, 255}
    assert main(["segment", str(ortho), "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path / "p.png"),
                 "--set", "output=probability", "--set", "tile_px=128", "-q"]) == 0
    assert read_image(tmp_path / "p.png", grayscale=True).shape == img.shape[:2]
    assert (tmp_path / "p.json").exists()
    assert main(["segment", str(ortho), "--model", str(tmp_path / "nope.onnx"), "--out", str(tmp_path / "x.tif")]) == 2
    assert "nope.onnx: model not found" in capsys.readouterr().err
    assert main(["evaluate", "mask", "--pred", str(tmp_path / "p.png"), "--gt", str(tiny_town / "ortho/trees.png")]) == 0


def test_streamed_geotiff_segmentation_equals_in_memory(tiny_town, tmp_path):
    from gsrecon.core.io.rasters import read_geotiff
    from gsrecon.seg.infer import _Runner, predict, segment
    from gsrecon.seg.config import SegmentConfig

    torch.manual_seed(2)
    net = UNet(UNetConfig(base_channels=8, depth=3)).eval()
    torch.save({"config": {"base_channels": 8, "depth": 3}, "state_dict": net.state_dict()}, tmp_path / "m.pt")
    cfg = SegmentConfig(tile_px=96, overlap_px=32, output="probability")
    segment(tiny_town / "ortho/ortho.tif", tmp_path / "m.pt", tmp_path / "p.tif", cfg)
    streamed_r = read_geotiff(tmp_path / "p.tif")
    streamed, _ = streamed_r.array, streamed_r.grid
    img_r = read_geotiff(tiny_town / "ortho/ortho.tif")
    img, _ = img_r.array, img_r.grid
    np.testing.assert_allclose(streamed, predict(img, _Runner(tmp_path / "m.pt"), cfg), atol=tol("streamed_vs_memory"))


def test_mask_metrics_on_another_grid():
    """A mask on a coarser, shifted grid is read at the reference's pixel centres; only the
    overlap (and the valid part of the prediction) is scored."""
    from gsrecon.core.frames import RasterGrid
    from gsrecon.eval.masks import mask_metrics_on_grid

    gt_grid = RasterGrid(x0=0.0, y0=10.0, gsd_m=0.5, width=20, height=20)     # x 0..10, y 0..10
    x, y = gt_grid.centres()
    gt = (x < 5).astype(np.uint8)                                                # west half is "tree"
    pred_grid = RasterGrid(x0=-2.0, y0=10.0, gsd_m=1.0, width=10, height=10)   # x -2..8, y 0..10
    px, _ = pred_grid.centres()
    pred = (px < 5).astype(np.uint8)
    m = mask_metrics_on_grid(pred, pred_grid, gt, gt_grid)
    assert m["scored_share"] == pytest.approx(0.8)                              # x 8..10 is not covered
    assert m["dice"] == 1.0 and m["accuracy"] == 1.0
    shifted = (px < 4).astype(np.uint8)                                          # one metre short
    m = mask_metrics_on_grid(shifted, pred_grid, gt, gt_grid)
    assert m["recall"] == pytest.approx(0.8) and m["precision"] == 1.0
    valid = px >= 2                                                              # nothing valid west of x=2
    m = mask_metrics_on_grid(pred, pred_grid, gt, gt_grid, valid)
    assert m["scored_share"] == pytest.approx(0.6) and m["dice"] == 1.0
    with pytest.raises(InputDataError, match="overlap"):
        mask_metrics_on_grid(pred, RasterGrid(x0=100.0, y0=10.0, gsd_m=1.0, width=10, height=10), gt, gt_grid)


def test_the_tiling_is_chosen_for_the_fewest_pixels_seen():
    from gsrecon.seg.config import SegmentConfig
    from gsrecon.seg.infer import TILE_RANGE_PX, choose_tiling, tiled_pixels

    cfg = choose_tiling(SegmentConfig(), 4096, 4096, 16)
    assert (cfg.tile_px, cfg.batch_size) == (448, 2)
    assert tiled_pixels(4096, 4096, 448, 32) < tiled_pixels(4096, 4096, 256, 32) * 0.85
    assert choose_tiling(SegmentConfig(), 120, 175, 16).tile_px == 256          # one tile: the smallest
    assert choose_tiling(SegmentConfig(), 120, 175, 16).batch_size == 4
    rng = np.random.default_rng(0)
    for h, w in rng.integers(100, 6000, size=(50, 2)):
        t = choose_tiling(SegmentConfig(), int(h), int(w), 16).tile_px
        assert TILE_RANGE_PX[0] <= t <= TILE_RANGE_PX[1] and t % 32 == 0
        assert tiled_pixels(h, w, t, 32) <= tiled_pixels(h, w, 256, 32)
    with pytest.raises(ConfigError, match="no tile size to choose"):
        SegmentConfig(overlap_px=600)
    with pytest.raises(ConfigError, match="overlap_px must be >= 0"):
        SegmentConfig(overlap_px=-1)
    fixed = choose_tiling(SegmentConfig(tile_px=96, batch_size=3), 4096, 4096, 16)
    assert (fixed.tile_px, fixed.batch_size) == (96, 3)                            # given values are kept


def test_tiled_pixels_counts_what_the_model_sees():
    from gsrecon.seg.config import SegmentConfig
    from gsrecon.seg.infer import ArraySource, choose_tiling, predict_rows, tiled_pixels

    seen = []

    class Counting:
        multiple = 16
        kind = "test"

        def __call__(self, x):
            seen.append(x.shape)
            return np.zeros((x.shape[0], x.shape[2], x.shape[3]), dtype=np.float32)

    img = np.zeros((300, 530, 3), dtype=np.uint8)
    for cfg in (SegmentConfig(tile_px=96, overlap_px=32, batch_size=5), SegmentConfig(overlap_px=32)):
        seen.clear()
        rows = list(predict_rows(ArraySource(img), Counting(), cfg))
        assert sum(len(b) for _, b in rows) == 300
        chosen = choose_tiling(cfg, 300, 530, 16)
        t = chosen.tile_px
        assert {s[2:] for s in seen} == {(t, t)}
        assert sum(s[0] for s in seen) * t * t == tiled_pixels(300, 530, t, 32)
        assert max(s[0] for s in seen) == chosen.batch_size
