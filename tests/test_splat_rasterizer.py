"""The tiled rasterizer against the dense reference, closed-form cases, and bad input."""

import math

import pytest
import torch

from gsrecon.core.errors import InputDataError, ShapeError
from gsrecon.splat import rasterize, rasterize_dense
from gsrecon.splat.projection import project_gaussians
from tolerances import tol

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
# float32 tolerances, with their evidence: tests/tolerances.py
TOL = {"image": tol("raster_image"), "grad_rel": tol("raster_grad_rel")}
OUTPUTS = ["color", "alpha", "depth", "normal"]


def random_scene(n, width, height, seed, *, camera_model="pinhole", dtype=torch.float32, spread=1.5,
                 scale=(0.02, 0.3), channels=3, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([spread, spread, 0.6], dtype=dtype)
    means[:, 2] += 5.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * (scale[1] - scale[0]) + scale[0]
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.95 + 0.02
    colors = torch.rand(n, channels, generator=g, dtype=dtype)
    # a camera slightly rotated and shifted
    a = 0.1
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = torch.tensor([0.2, -0.1, 0.3], dtype=dtype)
    if camera_model == "pinhole":
        K = torch.tensor([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]], dtype=dtype)
    else:  # metres to pixels: the scene's +-3 m onto the image
        s = width / 6.0
        K = torch.tensor([[s, 0, width / 2], [0, s, height / 2], [0, 0, 1]], dtype=dtype)
    to = lambda t: t.to(device)
    return [to(t) for t in (means, quats, scales, opac, colors)], to(viewmat), to(K)


def render_both(params, viewmat, K, width, height, **kw):
    fast_p = [p.clone().requires_grad_(True) for p in params]
    ref_p = [p.clone().requires_grad_(True) for p in params]
    fast = rasterize(*fast_p, viewmat, K, width, height, **kw)
    ref = rasterize_dense(*ref_p, viewmat, K, width, height, **kw)
    g = torch.Generator().manual_seed(123)
    ups = {k: torch.randn(getattr(fast, k).shape, generator=g, dtype=params[0].dtype).to(params[0].device)
           for k in OUTPUTS}  # one random upstream gradient shared by both
    sum((getattr(fast, k) * ups[k]).sum() for k in OUTPUTS).backward()
    sum((getattr(ref, k) * ups[k]).sum() for k in OUTPUTS).backward()
    return fast, ref, fast_p, ref_p


def assert_match(fast, ref, fast_p, ref_p):
    for k in OUTPUTS:
        torch.testing.assert_close(getattr(fast, k), getattr(ref, k), atol=TOL["image"], rtol=0, msg=k)
    names = ["means", "quats", "scales", "opacities", "colors"]
    for name, a, b in zip(names, fast_p, ref_p):
        scale = b.grad.abs().max().clamp_min(1e-6)
        err = (a.grad - b.grad).abs().max() / scale
        assert err < TOL["grad_rel"], f"d/d{name}: relative error {err:.2e}"
    scale = ref.means2d.grad.abs().max().clamp_min(1e-6)
    assert ((fast.means2d.grad - ref.means2d.grad).abs().max() / scale) < TOL["grad_rel"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("camera_model", ["pinhole", "ortho"])
@pytest.mark.parametrize("seed", range(6))
def test_fast_matches_dense_reference(seed, camera_model, device):
    n = [1, 7, 60, 200, 400, 800][seed]
    w, h = [(33, 17), (40, 30), (48, 48), (64, 40), (50, 70), (64, 64)][seed]
    params, vm, K = random_scene(n, w, h, seed, camera_model=camera_model, device=device)
    bg = torch.tensor([0.1, 0.5, 0.9], device=device) if seed % 2 else None
    assert_match(*render_both(params, vm, K, w, h, camera_model=camera_model, background=bg))


@pytest.mark.parametrize("tile_size", [1, 4, 7, 8, 16, 32, None])
def test_tile_size_does_not_change_the_image(tile_size):
    params, vm, K = random_scene(300, 45, 37, 11)
    assert_match(*render_both(params, vm, K, 45, 37, tile_size=tile_size))


def test_the_default_tile_size_follows_the_gaussians_size():
    from gsrecon.splat.tiling import choose_tile_size

    def chosen(scale):
        (means, quats, scales, opac, _), vm, K = random_scene(3000, 256, 256, 3, scale=scale)
        p = project_gaussians(means, quats / quats.norm(dim=-1, keepdim=True), scales, vm, K, "pinhole",
                              0.01, 1e10, 0.3)
        return choose_tile_size(p.means2d, p.cov2d, opac, p.valid, 256, 256)

    assert chosen((0.002, 0.006)) == 4          # about a pixel: small tiles evaluate fewer empty pixels
    assert chosen((0.3, 0.6)) == 16             # tens of pixels: large tiles bin fewer pairs



def test_overdraw_moves_the_choice_to_larger_tiles(monkeypatch):
    """Under heavy overdraw a tile stops after the front of its list, so most pairs are binned but never
    composited: the choice must weigh that (gsplat's garden scene, docs/benchmarks.md)."""
    from gsrecon.splat import tiling

    (means, quats, scales, opac, _), vm, K = random_scene(20000, 128, 128, 3, scale=(0.15, 0.3))
    p = project_gaussians(means, quats / quats.norm(dim=-1, keepdim=True), scales, vm, K, "pinhole",
                          0.01, 1e10, 0.3)
    args = (p.means2d, p.cov2d, opac, p.valid, 128, 128)
    assert tiling.choose_tile_size(*args) == 16
    monkeypatch.setattr(tiling, "REACH", 1e9)    # as if every tile composited its whole list
    assert tiling.choose_tile_size(*args) == 8

def test_opaque_scene_early_termination_matches():
    """Many opaque Gaussians: pixels reach T < 1e-4 and whole tiles stop early."""
    params, vm, K = random_scene(600, 48, 32, 5, scale=(0.2, 0.6))
    params[3] = torch.full_like(params[3], 0.98)
    fast, ref, fp, rp = render_both(params, vm, K, 48, 32)
    assert (fast.alpha > 1 - 1e-3).float().mean() > 0.5
    assert_match(fast, ref, fp, rp)


def test_feature_channels_any_c():
    params, vm, K = random_scene(100, 32, 24, 3, channels=7)
    assert_match(*render_both(params, vm, K, 32, 24, background=torch.linspace(0, 1, 7)))


def test_special_gaussians():
    """Behind the camera, beyond far, off-screen, huge, tiny, nearly degenerate (one scale -> 0)."""
    means = torch.tensor([[0, 0, -2.0], [0, 0, 0.005], [30, 0, 5], [0.3, 0.1, 4], [0, 0, 3],
                          [-0.4, 0.2, 6], [0.5, 0.5, 5], [0, 0, 2e10]])
    scales = torch.tensor([[0.3] * 3, [0.3] * 3, [0.3] * 3, [8.0, 6.0, 5.0], [1e-4, 1e-4, 1e-4],
                           [0.5, 0.4, 1e-7], [0.2, 1e-6, 0.3], [0.3] * 3])
    quats = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
    opac = torch.tensor([0.9, 0.9, 0.9, 0.5, 0.9, 0.8, 0.7, 0.9])
    colors = torch.rand(8, 3, generator=torch.Generator().manual_seed(1))
    K = torch.tensor([[40.0, 0, 20], [0, 40, 15], [0, 0, 1]])
    fast, ref, fp, rp = render_both([means, quats, scales, opac, colors], torch.eye(4), K, 40, 30)
    assert_match(fast, ref, fp, rp)
    r = fast.radii
    assert (r[0] == 0).all() and (r[1] == 0).all(), "behind / closer than near must be culled"
    assert (r[2] == 0).all(), "off-screen must be culled"
    assert (r[7] == 0).all(), "beyond far must be culled"
    assert (r[3] > 20).all() and (r[4] > 0).all() and (r[5] > 0).all()


def test_single_pixel_and_empty_scene():
    params, vm, K = random_scene(50, 1, 1, 2)
    K = torch.tensor([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])
    assert_match(*render_both(params, vm, K, 1, 1))
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    bg = torch.tensor([0.2, 0.3, 0.4])
    out = rasterize(*empty, vm, K, 5, 4, background=bg)
    assert out.color.shape == (4, 5, 3) and torch.allclose(out.color, bg.expand(4, 5, 3))
    assert (out.alpha == 0).all() and out.radii.shape == (0, 2)


@pytest.mark.parametrize("camera_model", ["pinhole", "ortho"])
def test_float64_gradcheck(camera_model):
    params, vm, K = random_scene(6, 10, 8, 7, camera_model=camera_model, dtype=torch.float64, spread=0.6,
                                 scale=(0.1, 0.4))
    bg = torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)

    def f(means, quats, scales, opac, colors):
        r = rasterize(means, quats, scales, opac, colors, vm, K, 10, 8, camera_model=camera_model,
                      background=bg, tile_size=4)
        return r.color, r.alpha, r.depth, r.normal

    inputs = [p.clone().requires_grad_(True) for p in params]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_sphere_projection_closed_form():
    """An isotropic Gaussian (a 'sphere' of std s) at depth z projects to std f s / z, centred at
    (f x / z + cx, f y / z + cy)."""
    f, cx, cy, s, z, eps2d = 200.0, 64.0, 48.0, 0.25, 4.0, 0.3
    means = torch.tensor([[0.0, 0.0, z], [0.8, -0.4, z]])
    quats = torch.tensor([[1.0, 0, 0, 0], [0.3, 0.5, -0.2, 0.7]])
    scales = torch.full((2, 3), s)
    K = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    p = project_gaussians(means, quats, scales, torch.eye(4), K, "pinhole", 0.01, 1e10, eps2d)
    torch.testing.assert_close(p.means2d[0], torch.tensor([cx, cy]))
    torch.testing.assert_close(p.means2d[1], torch.tensor([f * 0.8 / z + cx, f * -0.4 / z + cy]))
    expected = (f * s / z) ** 2 + eps2d
    torch.testing.assert_close(p.cov2d[0], torch.tensor([expected, 0.0, expected]))
    # rendered: the pixel at the centre has alpha = o (at the exact centre of pixel (64, 48) -> 63.5?)
    K2 = torch.tensor([[f, 0, cx + 0.5], [0, f, cy + 0.5], [0, 0, 1]])  # put the mean on pixel centre (64, 48)
    r = rasterize(means[:1], quats[:1], scales[:1], torch.tensor([0.8]), torch.ones(1, 1), torch.eye(4), K2, 128, 96)
    assert r.alpha[48, 64, 0].item() == pytest.approx(0.8, rel=1e-6)
    # one pixel to the right: 0.8 exp(-1 / (2 sigma^2))
    assert r.alpha[48, 65, 0].item() == pytest.approx(0.8 * math.exp(-0.5 / expected), rel=1e-5)
    # the radius reaches where alpha = 1/255: sqrt(2 ln(255 o)) sigma
    sigma = math.sqrt(expected)
    assert r.radii[0, 0].item() == math.ceil(math.sqrt(2 * math.log(255 * 0.8)) * sigma * (1 + 1e-5) + 1e-6)


def test_two_gaussians_hand_case():
    """A 4x4 ortho render of two axis-aligned Gaussians, values typed in by hand.

    Gaussian A (front, z = 1): centre on pixel (1, 1), sigma^2 = 1 px^2 (+ eps2d 0), o = 0.5, colour 1.
    Gaussian B (back,  z = 2): centre on pixel (2, 1), sigma^2 = 1 px^2, o = 0.5, colour 0.
    Pixel (1, 1): alpha_A = 0.5, alpha_B = 0.5 e^-0.5 = 0.30327; colour = 0.5; alpha = 0.5 + 0.5 * 0.30327.
    Pixel (3, 1): alpha_A = 0.5 e^-2 = 0.067668; alpha_B = 0.30327; colour = 0.067668.
    """
    means = torch.tensor([[1.5, 1.5, 1.0], [2.5, 1.5, 2.0]])  # ortho K = identity: metres = pixels
    quats = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    scales = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    opac = torch.tensor([0.5, 0.5])
    colors = torch.tensor([[1.0], [0.0]])
    r = rasterize(means, quats, scales, opac, colors, torch.eye(4), torch.eye(3), 4, 4, camera_model="ortho",
                  eps2d=0.0)
    aB = 0.5 * math.exp(-0.5)
    assert r.color[1, 1, 0].item() == pytest.approx(0.5, abs=1e-7)
    assert r.alpha[1, 1, 0].item() == pytest.approx(0.5 + 0.5 * aB, abs=1e-7)
    aA = 0.5 * math.exp(-2.0)
    assert r.color[1, 3, 0].item() == pytest.approx(aA, abs=1e-7)
    assert r.alpha[1, 3, 0].item() == pytest.approx(aA + (1 - aA) * aB, abs=1e-7)
    assert r.depth[1, 1, 0].item() == pytest.approx(0.5 * 1.0 + 0.5 * aB * 2.0, abs=1e-6)


def test_transmittance_stop_rule():
    """Five Gaussians of alpha 0.98 on one pixel: T goes 1, 2e-2, 4e-4, 8e-6: the third would take T
    to 8e-6 < 1e-4, so the pixel stops after two (T stays 4e-4)."""
    n = 5
    means = torch.tensor([[0.5, 0.5, float(z)] for z in range(1, n + 1)])
    r = rasterize(means, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 10.0), torch.full((n,), 0.98),
                  torch.arange(1.0, n + 1)[:, None], torch.eye(4), torch.eye(3), 1, 1, camera_model="ortho")
    a = 0.98 * math.exp(-0.0)  # the mean sits on the pixel centre
    assert r.color[0, 0, 0].item() == pytest.approx(a * 1 + (1 - a) * a * 2, rel=1e-6)
    assert r.alpha[0, 0, 0].item() == pytest.approx(a + (1 - a) * a, rel=1e-6)


def test_normals_face_the_camera_and_are_shortest_axes():
    means = torch.tensor([[0.0, 0.0, 4.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]])
    scales = torch.tensor([[0.5, 0.5, 1e-3]])     # a disc in the xy plane: normal +-z
    K = torch.tensor([[50.0, 0, 8], [0, 50, 8], [0, 0, 1]])
    r = rasterize(means, quats, scales, torch.tensor([0.9]), torch.ones(1, 3), torch.eye(4), K, 16, 16)
    n = r.normal[8, 8] / r.alpha[8, 8]
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, -1.0]), atol=1e-6, rtol=0)  # towards the camera


@pytest.mark.parametrize("change, match", [
    (lambda a: a.update(means=torch.zeros(5, 2)), r"means must be \[N, 3\]"),
    (lambda a: a.update(quats=torch.zeros(4, 4)), r"quats must be \[N, 4\] with N = 5, got \[4, 4\]"),
    (lambda a: a.update(colors=torch.zeros(5)), r"colors must be \[N, C\]"),
    (lambda a: a.update(viewmat=torch.eye(3)), r"viewmat must be \[4, 4\]"),
    (lambda a: a["means"].__setitem__((0, 0), float("nan")), "means contains NaN"),
    (lambda a: a["scales"].__setitem__((1, 2), 0.0), "scales must be > 0"),
    (lambda a: a["scales"].__setitem__((1, 2), -0.1), "scales must be > 0"),
    (lambda a: a["opacities"].__setitem__(0, 1.5), r"opacities must be in \[0, 1\]"),
    (lambda a: a.update(width=0), "width must be a positive integer"),
    (lambda a: a.update(height=2.5), "height must be a positive integer"),
    (lambda a: a.update(camera_model="fisheye"), "unknown camera_model"),
    (lambda a: a.update(background=torch.zeros(4)), r"background must be \[3\]"),
])
@pytest.mark.parametrize("fn", [rasterize, rasterize_dense])
def test_bad_input_is_a_clear_value_error(fn, change, match):
    (means, quats, scales, opac, colors), vm, K = random_scene(5, 8, 8, 0)
    args = dict(means=means, quats=quats, scales=scales, opacities=opac, colors=colors, viewmat=vm, K=K,
                width=8, height=8)
    kw = {}
    change(args)
    if "camera_model" in args:
        kw["camera_model"] = args.pop("camera_model")
    if "background" in args:
        kw["background"] = args.pop("background")
    with pytest.raises(ValueError, match=match) as e:
        fn(**args, **kw)
    assert isinstance(e.value, (ShapeError, InputDataError))


def test_the_thread_count_does_not_change_a_bit():
    """A Ray worker (one thread) and the in-process fit (two) must take the same steps: no product may
    split its sums by thread, including the one-item batches at the end of a round."""
    params, vm, K = random_scene(3000, 160, 120, 2, scale=(0.01, 0.05))
    threads = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            for ts in (4, 8, 16):
                p = [x.clone().requires_grad_(True) for x in params]
                r = rasterize(*p, vm, K, 160, 120, tile_size=ts, background=torch.tensor([0.1, 0.2, 0.3]))
                (r.color.square().sum() + r.depth.sum() + r.alpha.sum() + r.normal.sum()).backward()
                out[n, ts] = [r.color.detach(), r.depth.detach()] + [x.grad for x in p]
    finally:
        torch.set_num_threads(threads)
    for ts in (4, 8, 16):
        for a, b in zip(out[1, ts], out[2, ts]):
            assert torch.equal(a, b), ts


def test_the_batch_size_does_not_change_a_bit():
    """The default batch bound follows the thread count (:func:`batch_elems`), so one item per batch, the
    one-thread default and the several-thread default must give the same image and gradients."""
    from gsrecon.splat.rasterizer import MAX_BATCH_ELEMS, ONE_THREAD_BATCH_ELEMS, batch_elems

    params, vm, K = random_scene(3000, 160, 120, 3, scale=(0.01, 0.08))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert batch_elems(torch.device("cpu")) == ONE_THREAD_BATCH_ELEMS
        torch.set_num_threads(2)
        assert batch_elems(torch.device("cpu")) == MAX_BATCH_ELEMS
    finally:
        torch.set_num_threads(threads)
    for ts in (4, 16):
        out = {}
        for elems in (1, ONE_THREAD_BATCH_ELEMS, MAX_BATCH_ELEMS):
            p = [x.clone().requires_grad_(True) for x in params]
            r = rasterize(*p, vm, K, 160, 120, tile_size=ts, max_batch_elems=elems)
            (r.color.square().sum() + r.depth.sum() + r.alpha.sum() + r.normal.sum()).backward()
            out[elems] = [r.color.detach(), r.depth.detach(), r.alpha.detach()] + [x.grad for x in p]
        for elems in (ONE_THREAD_BATCH_ELEMS, MAX_BATCH_ELEMS):
            for a, b in zip(out[1], out[elems]):
                assert torch.equal(a, b), (ts, elems)


def test_the_kept_alphas_give_the_gradients_of_recomputed_ones(monkeypatch):
    """Up to KEEP_ALPHA_MAX_SLOTS the forward keeps every slot's alpha for the backward; the reference
    recomputes them (a bound of 0): the same bits, and nothing kept when no gradient is wanted."""
    from gsrecon.splat import rasterizer as R

    params, vm, K = random_scene(2000, 96, 72, 5, scale=(0.01, 0.1))
    bg = torch.tensor([0.2, 0.1, 0.4])
    out = {}
    for bound in (R.KEEP_ALPHA_MAX_SLOTS, 0):
        monkeypatch.setattr(R, "KEEP_ALPHA_MAX_SLOTS", bound)
        for ts in (4, 16):
            p = [x.clone().requires_grad_(True) for x in params]
            r = rasterize(*p, vm, K, 96, 72, tile_size=ts, background=bg)
            (r.color.square().sum() + r.depth.sum() + r.alpha.sum() + r.normal.sum()).backward()
            out[bound, ts] = [r.color.detach(), r.alpha.detach(), r.means2d.grad] + [x.grad for x in p]
    for ts in (4, 16):
        for a, b in zip(out[R.KEEP_ALPHA_MAX_SLOTS, ts], out[0, ts]):
            assert torch.equal(a, b), ts
    # with no gradient wanted the forward keeps nothing
    seen = []
    real = R._ItemEval.__init__

    def spy(self, *a, reuse=False, **kw):
        seen.append(reuse)
        real(self, *a, reuse=reuse, **kw)

    monkeypatch.setattr(R, "KEEP_ALPHA_MAX_SLOTS", 1 << 24)
    monkeypatch.setattr(R._ItemEval, "__init__", spy)
    p = [x.clone().requires_grad_(True) for x in params]
    r = rasterize(*p, vm, K, 96, 72, tile_size=4)
    r.color.sum().backward()
    n_fwd = seen.index(True)
    assert n_fwd > 0 and all(seen[n_fwd:]) and not any(seen[:n_fwd])   # forward computes, backward reuses
