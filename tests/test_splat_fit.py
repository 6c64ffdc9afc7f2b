"""Per-block training mechanics on a toy scene: losses, densification with optimiser surgery,
deterministic resume from a checkpoint, PLY round trip, orthographic export conventions."""

import math

import numpy as np
import pytest
import torch
from tolerances import tol

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.frames import RasterGrid, look_at
from gsrecon.splat.artifacts import crop_box
from gsrecon.splat.block import split_views, train
from gsrecon.splat.config import DensifyConfig, ExportConfig, FitConfig, quality_config
from gsrecon.splat.export import gaussian_points, render_ortho
from gsrecon.splat.gaussians import PARAM_NAMES, Gaussians, View
from gsrecon.splat.lightning import evaluate_views, pl, view_order
from gsrecon.splat.losses import depth_normals, depth_to_points, expected_depth, psnr, ssim
from gsrecon.splat.strategy import Densifier, replace_parameters


def checker_plane(n=24, size=8.0, z=0.0, seed=0):
    """Flat, nearly opaque Gaussians on z = ``z`` with a 2 x 2 colour checker (red x<0, blue x>=0,
    green tint y>=0)."""
    xs = (np.arange(n) + 0.5) / n * size - size / 2
    X, Y = np.meshgrid(xs, xs)
    xyz = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    rgb = np.where(xyz[:, :1] < 0, [[0.9, 0.1, 0.1]], [[0.1, 0.1, 0.9]])
    rgb[:, 1] = np.where(xyz[:, 1] >= 0, 0.7, 0.1)
    g = Gaussians.from_points(xyz, rgb, max_sh_degree=1, init_opacity=0.98)
    with torch.no_grad():
        g.log_scales[:, 2] = math.log(1e-3)   # flat discs facing up
    return g


def toy_views(g, n=6, size=48, height=10.0):
    """Pinhole views of ``g`` from above, rendered with the true Gaussians."""
    K = torch.tensor([[40.0, 0, size / 2], [0, 40.0, size / 2], [0, 0, 1]])
    views = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = (2.0 * math.cos(a), 2.0 * math.sin(a), height)
        vm = torch.tensor(look_at(eye, (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)), dtype=torch.float32)
        v = View(f"v{i}", torch.zeros(size, size, 3), vm, K)
        with torch.no_grad():
            v.image = g.render(v, sh_degree=0).color.clamp(0, 1)
        views.append(v)
    return views


def perturbed(g, seed=1):
    """A start point: the true centres jittered, grey, half-transparent, round."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        xyz = g.means + 0.05 * torch.randn(g.means.shape, generator=gen)
        return Gaussians.from_points(xyz.numpy(), np.full((len(g), 3), 0.5), max_sh_degree=1, init_opacity=0.3)


def small_cfg(**kw):
    base = dict(iterations=12, sh_interval=6, beta_normal=0.05, normal_from_iter=2, gamma_scale=1.0,
                checkpoint_every=6, log_images_every=6, holdout_every=0, tile_size=8,
                densify=DensifyConfig(start_iter=2, stop_iter=10, interval=4, grad_threshold=1e-5,
                                      reset_interval=8, max_gaussians=5000))
    base.update(kw)
    return FitConfig(**base)


@pytest.fixture(scope="module")
def scene():
    g = checker_plane()
    return g, toy_views(g)


def test_training_improves_the_fit_and_densifies(scene, tmp_path):
    truth, views = scene
    start = perturbed(truth)
    before = evaluate_views(start, views, sh_degree=0)["psnr_db"]
    n0 = len(start)
    # learning rates raised so that a few dozen steps suffice on this toy scene
    cfg = small_cfg(iterations=40, checkpoint_every=20, log_images_every=20, lr_sh=0.05, lr_opacity=0.1,
                    densify=DensifyConfig(start_iter=5, stop_iter=30, interval=10, grad_threshold=2e-5,
                                          reset_interval=0, max_gaussians=5000))
    module = train(start, views, cfg, extent=6.0, out=tmp_path)
    after = evaluate_views(module.gaussians, views, sh_degree=1)["psnr_db"]
    assert after > before + 3, (before, after)
    assert len(module.gaussians) > n0                         # clone / split happened
    opt = module.optimizers().optimizer
    for group in opt.param_groups:                            # Adam state follows every parameter change
        p = group["params"][0]
        assert p is getattr(module.gaussians, group["name"])
        st = opt.state.get(p)
        assert st and st["exp_avg"].shape == p.shape
    assert (tmp_path / "checkpoints/last.ckpt").exists()
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events, "no TensorBoard log written"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    # the per-step scalars are logged on the steps the trainer writes (every LOG_EVERY = 10)
    steps = [e.step for e in acc.Scalars("train/loss")]
    assert len(steps) == 4 and {"train/photometric", "train/n_gaussians"} <= set(acc.Tags()["scalars"])


def test_resume_reaches_the_same_result_as_an_uninterrupted_run(scene, tmp_path):
    truth, views = scene
    cfg = small_cfg()
    full = train(perturbed(truth), views, cfg, extent=6.0, out=tmp_path / "full", logger=False)

    class Kill(pl.Callback):   # the process dies after iteration 8 (last checkpoint: iteration 6)
        def on_train_batch_start(self, trainer, *args):
            if trainer.global_step >= 8:
                raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        train(perturbed(truth), views, cfg, extent=6.0, out=tmp_path / "killed", logger=False, callbacks=[Kill()])
    assert torch.load(tmp_path / "killed/checkpoints/last.ckpt", weights_only=False)["global_step"] == 6
    resumed = train(perturbed(truth), views, cfg, extent=6.0, out=tmp_path / "killed", logger=False)
    assert resumed.global_step == full.global_step == cfg.iterations
    for n in PARAM_NAMES:
        a, b = getattr(full.gaussians, n), getattr(resumed.gaussians, n)
        assert a.shape == b.shape, n
        assert torch.allclose(a, b, atol=tol("resume"), rtol=0), (n, float((a - b).abs().max()))
    # and a restart from scratch without resume repeats the uninterrupted run (determinism)
    again = train(perturbed(truth), views, cfg, extent=6.0, out=tmp_path / "again", logger=False, resume=False)
    assert torch.equal(again.gaussians.means, full.gaussians.means)


def test_replace_parameters_keeps_and_appends_adam_moments():
    g = checker_plane(n=4)
    opt = torch.optim.Adam([{"params": [getattr(g, n)], "lr": 0.01, "name": n} for n in PARAM_NAMES])
    loss = sum(getattr(g, n).sum() for n in PARAM_NAMES)
    loss.backward()
    opt.step()
    old = opt.state[g.means]["exp_avg"].clone()
    keep = torch.ones(len(g), dtype=torch.bool)
    keep[0] = False
    extra = {n: getattr(g, n).data[:2].clone() for n in PARAM_NAMES}
    replace_parameters(g, opt, keep, extra)
    assert len(g) == 16 - 1 + 2
    st = opt.state[g.means]
    assert torch.equal(st["exp_avg"][:15], old[1:]) and (st["exp_avg"][15:] == 0).all()
    opt.zero_grad()
    sum(getattr(g, n).sum() for n in PARAM_NAMES).backward()
    opt.step()                                                 # shapes consistent: the step runs


def test_densifier_clones_small_splits_large_and_prunes_transparent():
    g = checker_plane(n=4)
    with torch.no_grad():
        g.log_scales[:8, :2] = math.log(2.0)     # 8 large (split) ...
        g.log_scales[8:, :2] = math.log(0.05)    # ... and 8 small (clone) against 0.01 x extent 10 m
        g.opacity_logits[-1] = -10.0             # one transparent (pruned)
    opt = torch.optim.Adam([{"params": [getattr(g, n)], "lr": 0.01, "name": n} for n in PARAM_NAMES])
    d = Densifier(DensifyConfig(grad_threshold=1e-3), scene_extent=10.0)
    grads = torch.full((16, 2), 1.0)
    d.accumulate(grads, torch.ones(16, 2, dtype=torch.int32), 10, 10)
    out = d.densify_and_prune(g, opt, torch.Generator().manual_seed(0), prune_big=False)
    assert out["cloned"] == 8 and out["split"] == 8 and out["pruned"] == 1
    assert len(g) == 16 + 8 + 8 - 1              # +8 clones, +16 children -8 parents, -1 pruned
    assert (g.scales.max(dim=-1).values[-16:] < 2.0).all()   # split children shrunk


def test_view_order_is_a_seeded_permutation_per_epoch():
    seq = [view_order(it, 5, seed=3) for it in range(1, 11)]
    assert sorted(seq[:5]) == list(range(5)) and sorted(seq[5:]) == list(range(5))
    assert seq == [view_order(it, 5, seed=3) for it in range(1, 11)]
    assert seq != [view_order(it, 5, seed=4) for it in range(1, 11)]


def test_ply_round_trip_keeps_every_parameter(tmp_path):
    g = perturbed(checker_plane(n=5))
    with torch.no_grad():
        g.sh_rest.normal_()
    g.to_ply(tmp_path / "g.ply", origin=(1000.0, 2000.0, 5.0))
    h = Gaussians.from_ply(tmp_path / "g.ply", origin=(1000.0, 2000.0, 5.0))
    assert h.max_sh_degree == g.max_sh_degree
    for n in PARAM_NAMES:
        assert torch.allclose(getattr(g, n), getattr(h, n), atol=tol("gaussian_ply")), n
    with pytest.raises(InputDataError, match="not a Gaussian PLY"):
        from gsrecon.core.io.clouds import PointCloud, write_ply

        write_ply(tmp_path / "plain.ply", PointCloud(np.zeros((3, 3))))
        Gaussians.from_ply(tmp_path / "plain.ply")


def test_ortho_render_follows_the_raster_convention():
    g = checker_plane(z=2.5)
    origin = np.array([100.0, 200.0, 10.0])     # local frame: world = local + origin
    grid = RasterGrid.covering(100 - 3, 200 - 3, 100 + 3, 200 + 3, 0.25)
    ortho, dsm, alpha = render_ortho(g, origin, grid)
    on = alpha > 0.5
    assert on.mean() > 0.95
    assert np.nanmedian(np.abs(dsm[on] - 12.5)) < 0.01        # z = 2.5 local + 10 origin
    # pixel (col, row) centre = (x0 + (col + 0.5) gsd, y0 - (row + 0.5) gsd): west red, east blue, north green
    col_w, row_n, _ = grid.world_to_index(98.5, 201.5)
    col_e, row_s, _ = grid.world_to_index(101.5, 198.5)
    assert ortho[row_n, col_w, 0] > 180 and ortho[row_n, col_w, 1] > 140       # north-west: red + green
    assert ortho[row_s, col_e, 2] > 180 and ortho[row_s, col_e, 1] < 60        # south-east: blue


def test_crop_box_opens_the_sides_no_fitted_block_continues():
    """2 x 2 grid: each block keeps its inner sides and is open on the scene's outer edge; when a
    block could not be fitted, its neighbours are open towards it too."""
    inf = float("inf")
    boxes = {(i, j): [10.0 * i, 20.0 * j, 10.0 * (i + 1), 20.0 * (j + 1)] for i in (0, 1) for j in (0, 1)}
    blocks = [{"block_id": f"b{i}{j}", "core_box": box} for (i, j), box in boxes.items()]
    by = {b["block_id"]: b for b in blocks}
    assert crop_box(by["b00"], blocks) == [-inf, -inf, 10.0, 20.0]
    assert crop_box(by["b11"], blocks) == [10.0, 20.0, inf, inf]
    assert crop_box(by["b10"], blocks) == [10.0, -inf, inf, 20.0]
    fitted = [b for b in blocks if b["block_id"] != "b01"]                    # north-west block missing
    assert crop_box(by["b00"], fitted) == [-inf, -inf, 10.0, inf]
    assert crop_box(by["b11"], fitted) == [-inf, 20.0, inf, inf]
    assert crop_box(by["b00"], [by["b00"]]) == [-inf, -inf, inf, inf]       # one block keeps everything
    # a block that only touches another at a corner is not continued by it
    diag = [by["b00"], by["b11"]]
    assert crop_box(by["b00"], diag) == [-inf, -inf, inf, inf]


def test_gaussian_points_filter_colour_and_normals():
    g = checker_plane(n=6)
    with torch.no_grad():
        g.opacity_logits[:6] = -5.0                            # transparent row filtered out
    cloud = gaussian_points(g, np.array([10.0, 0.0, 0.0]), ExportConfig(min_opacity=0.5, max_scale_m=2.0))
    assert len(cloud) == 36 - 6
    assert np.allclose(cloud.fields["normals"], [0, 0, 1], atol=1e-5)   # shortest axis, turned up
    assert np.allclose(cloud.xyz[:, 2], 0) and cloud.xyz[:, 0].min() > 10 - 4
    disc = gaussian_points(g, np.zeros(3), ExportConfig(min_opacity=0.5, max_scale_m=2.0, disc_samples=3))
    assert len(disc) == 4 * 30 and np.allclose(disc.xyz[:, 2], 0, atol=1e-6)


def test_losses_and_depth_normals():
    img = torch.rand(32, 32, 3)
    assert float(ssim(img, img)) == pytest.approx(1.0, abs=1e-5) and psnr(img, img) > 100
    # a tilted plane z = 10 + 0.5 x in camera space seen by a pinhole camera looking along +z
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]])
    u = (torch.arange(32) + 0.5 - 16) / 30
    depth = (10.0 / (1 - 0.5 * u))[None, :, None].expand(32, 32, 1).contiguous()
    P = depth_to_points(depth, K)
    assert torch.allclose(P[..., 2] - 0.5 * P[..., 0], torch.full((32, 32), 10.0), atol=1e-4)
    n, valid = depth_normals(depth, K, torch.eye(4))
    expect = torch.nn.functional.normalize(torch.tensor([0.5, 0.0, -1.0]), dim=0)   # facing the camera
    assert valid[1:-1, 1:-1].all() and torch.allclose(n[valid[..., 0]], expect.expand(900, 3), atol=1e-4)
    assert torch.equal(expected_depth(torch.tensor([[[2.0]]]), torch.tensor([[[0.5]]])), torch.tensor([[[4.0]]]))


def test_config_and_input_errors():
    with pytest.raises(ConfigError):
        FitConfig(iterations=0)
    with pytest.raises(ConfigError, match="unknown fit quality"):
        quality_config("ultra")
    assert quality_config("draft").iterations < quality_config("default").iterations < quality_config("high").iterations
    with pytest.raises(InputDataError, match=r"\[N, 3\]"):
        Gaussians.from_points(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(InputDataError, match="NaN"):
        Gaussians.from_points(np.array([[0.0, 0, np.nan]]), np.zeros((1, 3)))
    with pytest.raises(InputDataError, match="at least one view"):
        train(checker_plane(n=2), [], small_cfg(), extent=1.0, out="/nonexistent")
    names = [f"img_{k:02d}" for k in range(16)]
    assert split_views(names[::-1], 8) == ([n for k, n in enumerate(names) if k not in (7, 15)],
                                           ["img_07", "img_15"])
    assert split_views(["a", "b", "c"], 8) == (["a", "b", "c"], [])


def test_held_out_views_come_from_inside_the_flight():
    """A 4 x 8 grid of camera centres: the two held-out views lie inside the hull (not at a line
    end or on an outer line), spread over it; a single flight line falls back to the name rule."""
    names = [f"img_{k:02d}" for k in range(32)]
    centres = {n: (10.0 * (k // 8), 10.0 * (k % 8), 50.0) for k, n in enumerate(names)}
    train_names, test = split_views(names, 16, centres)
    assert len(test) == 2 and sorted(train_names + test) == names
    for n in test:
        x, y, _ = centres[n]
        assert 0 < x < 30 and 0 < y < 70
    assert centres[test[0]][0] != centres[test[1]][0]                            # from two flight lines
    line = {n: (0.0, 10.0 * k, 50.0) for k, n in enumerate(names)}
    assert split_views(names, 16, line) == split_views(names, 16)
