"""GaussianPro-style plane propagation on an analytic scene: a textured tilted plane seen by four
cameras, every image rendered exactly (ray-plane intersection), so the true depth and normal of
every pixel are known."""

import math

import numpy as np
import pytest
import torch
from tolerances import tol

from gsrecon.core.frames import look_at, pixel_rays
from gsrecon.core.errors import ConfigError
from gsrecon.splat.config import PropagationConfig
from gsrecon.splat.gaussians import View
from gsrecon.splat.propagation import _Scorer, aggregate_cost, covering_sources, nearest_sources, new_gaussians, propagate

W, H, F = 64, 48, 80.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
PLANE_N = np.array([-0.2, 0.0, 1.0]) / math.hypot(0.2, 1.0)      # z = 0.2 x, normal up


def texture(x, y):
    return (0.5 + 0.2 * np.sin(1.7 * x + 0.3 * y) + 0.15 * np.sin(0.4 * x - 2.3 * y + 1.0)
            + 0.1 * np.sin(3.1 * x + 2.9 * y + 2.0))


def render(eye, image_fn=texture):
    vm = look_at(eye, (eye[0], eye[1], 0.0), up=(0.0, 1.0, 0.0))
    o, d = pixel_rays(vm, K, W, H)
    t = -(o @ PLANE_N) / (d @ PLANE_N)                 # plane through the origin
    X = o + t[..., None] * d
    g = np.clip(image_fn(X[..., 0], X[..., 1]), 0, 1)
    depth = (X @ vm[:3, :3].T + vm[:3, 3])[..., 2]
    img = torch.tensor(np.repeat(g[..., None], 3, -1), dtype=torch.float32)
    return View(f"v{eye}", img, torch.tensor(vm, dtype=torch.float32), torch.tensor(K, dtype=torch.float32)), depth


@pytest.fixture(scope="module")
def scene():
    ref, depth = render((0.0, 0.0, 10.0))
    sources = [render(e)[0] for e in ((1.5, 0.0, 10.0), (-1.5, 0.0, 10.0), (0.0, 1.5, 10.0))]
    return ref, torch.tensor(depth, dtype=torch.float32), sources


def noisy_start(depth, seed=0):
    """Rendered depth 3 % off in smooth blobs, normals straight up (the plane is tilted 11 deg)."""
    gen = np.random.default_rng(seed)
    field = gen.normal(size=(H // 8 + 1, W // 8 + 1))
    field = np.kron(field, np.ones((8, 8)))[:H, :W]
    z = depth * (1 + 0.03 * torch.tensor(np.clip(field, -1, 1), dtype=torch.float32))
    normal = torch.zeros(H, W, 3)
    normal[..., 2] = 1.0
    return z[..., None], normal, torch.ones(H, W, 1)


def test_propagation_recovers_depth_and_normal_of_a_textured_plane(scene):
    ref, depth, sources = scene
    z0, n0, alpha = noisy_start(depth)
    cfg = PropagationConfig(interval=1, passes=3, n_sources=3, min_consistent=2)
    p = propagate(ref, z0, n0, alpha, sources, cfg, torch.Generator().manual_seed(0))
    rel0 = ((z0[..., 0] - depth).abs() / depth)
    rel = ((p.depth - depth).abs() / depth)[p.valid]
    inner = torch.zeros(H, W, dtype=torch.bool)
    inner[14:-14, 14:-14] = True                                   # every source sees the whole patch
    assert p.valid[inner].float().mean() > 0.95 and p.valid.float().mean() > 0.6
    assert rel.median() < 0.004 < rel0.median() / 4               # 3 % noise -> well under 0.5 %
    # normals: camera -> world, the true plane normal within a few degrees on most pixels
    nw = p.normal @ ref.viewmat[:3, :3]
    nw = torch.where(nw[..., 2:3] < 0, -nw, nw)
    ang = torch.rad2deg(torch.acos((nw @ torch.tensor(PLANE_N, dtype=torch.float32)).clamp(-1, 1)))[p.valid]
    assert ang.median() < 5.0                                      # from 11.3 deg (straight up)


def test_multi_view_check_rejects_pixels_no_source_confirms(scene):
    ref, depth, _ = scene
    other = lambda x, y: 0.5 + 0.4 * np.sin(5.0 * x * y)                            # a different surface texture
    wrong = [render(e, other)[0] for e in ((1.5, 0.0, 10.0), (-1.5, 0.0, 10.0), (0.0, 1.5, 10.0))]
    z0, n0, alpha = noisy_start(depth)
    cfg = PropagationConfig(interval=1, passes=1, n_sources=3, min_consistent=2)
    p = propagate(ref, z0, n0, alpha, wrong, cfg, torch.Generator().manual_seed(0))
    assert p.valid.float().mean() < 0.05


def test_new_gaussians_sit_on_the_surface_where_the_render_was_off(scene):
    ref, depth, sources = scene
    z0, n0, alpha = noisy_start(depth)
    cfg = PropagationConfig(interval=1, passes=3, rel_depth_threshold=0.02, max_new=100_000)
    p = propagate(ref, z0, n0, alpha, sources, cfg, torch.Generator().manual_seed(0))
    new = new_gaussians(ref, p, z0, alpha, cfg, torch.Generator().manual_seed(0), 0)
    off = p.valid & ((p.depth - z0[..., 0]).abs() / p.depth.clamp_min(1e-6) > 0.02)
    assert new is not None and len(new["means"]) == int(off.sum()) > 100
    height = new["means"].double() @ torch.tensor(PLANE_N)           # distance to the true plane
    assert height.abs().median() < 0.03                              # the render was up to 30 cm off
    capped = new_gaussians(ref, p, z0, alpha, PropagationConfig(max_new=50), torch.Generator().manual_seed(0), 0)
    assert len(capped["means"]) == 50


def test_fast_costs_equal_the_reference(scene):
    ref, depth, sources = scene
    sc = _Scorer(ref, sources, 3)
    gen = torch.Generator().manual_seed(1)
    pix = torch.rand(500, 2, generator=gen) * torch.tensor([W, H], dtype=torch.float32)
    n = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, -1.0]) + 0.3 * torch.randn(500, 3, generator=gen), dim=-1)
    d = -(8.0 + 4.0 * torch.rand(500, generator=gen)) * n[:, 2].abs()
    patch = sc.ref_patches(pix)
    ref_ncc = sc.costs_reference(pix, n, d, patch)
    fast = sc.costs(pix, n, d, *sc.centred(patch))
    assert ((ref_ncc == -1) == (fast == -1)).all()                   # the same samples leave the images
    assert (ref_ncc == -1).any() and (ref_ncc > -1).any()
    # a reference patch that leaves the reference image has no NCC (NaN) in both
    assert (torch.isnan(fast) == torch.isnan(ref_ncc)).all() and not torch.isnan(ref_ncc).all()
    assert torch.allclose(fast, ref_ncc, atol=tol("propagation_ncc"), equal_nan=True)


def test_nearest_sources_by_camera_centre(scene):
    ref, _, sources = scene
    far = render((6.0, 0.0, 10.0))[0]
    assert [v.name for v in nearest_sources(ref, [far] + sources + [ref], 3)] == [v.name for v in sources]


def test_covering_sources_are_the_views_that_see_the_surface_not_the_nearest_centres(scene):
    """A camera beside the reference but turned away (an oblique of a mixed flight) is the nearest centre and sees
    none of the reference's surface: the covering choice leaves it out for views that see the surface."""
    ref, depth, sources = scene
    vm = look_at((0.3, 0.0, 10.0), (40.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    turned = View("turned", sources[0].image, torch.tensor(vm, dtype=torch.float32), sources[0].K)
    far = render((6.0, 0.0, 10.0))[0]
    views = [ref, far, turned] + sources
    alpha = torch.ones(H, W, 1)
    assert "turned" in [v.name for v in nearest_sources(ref, views, 3)]
    chosen = covering_sources(ref, views, 3, depth[..., None], alpha, times=2)
    assert sorted(v.name for v in chosen) == sorted(v.name for v in sources)
    # nothing rendered: the nearest centres
    empty = covering_sources(ref, views, 3, depth[..., None], torch.zeros(H, W, 1))
    assert [v.name for v in empty] == [v.name for v in nearest_sources(ref, views, 3)]


def test_cost_of_the_best_sources_leaves_out_a_source_that_does_not_see_the_patch():
    ncc = torch.tensor([[0.9, 0.2], [-1.0, 0.3], [0.8, 0.1]])
    assert torch.allclose(aggregate_cost(ncc), 1 - ncc.mean(0))
    assert torch.allclose(aggregate_cost(ncc, 3), 1 - ncc.mean(0))
    assert torch.allclose(aggregate_cost(ncc, 2), torch.tensor([1 - 0.85, 1 - 0.25]))
    with pytest.raises(ConfigError, match="cost_sources"):
        PropagationConfig(n_sources=3, cost_sources=4)


def test_best_sources_cost_recovers_the_plane_where_one_source_sees_another_surface(scene):
    """A source that sees something else at a pixel (an occluder, a moving car) scores it by chance: averaged in,
    it pulls the plane off; the best two of three leave it out."""
    ref, depth, sources = scene
    other = lambda x, y: 0.5 + 0.4 * np.sin(5.0 * x * y)
    wrong = render((0.0, -1.5, 10.0), other)[0]
    z0, n0, alpha = noisy_start(depth)
    inner = torch.zeros(H, W, dtype=torch.bool)
    inner[14:-14, 14:-14] = True
    errs = {}
    for best in (0, 2):
        cfg = PropagationConfig(interval=1, passes=3, n_sources=3, min_consistent=2, cost_sources=best)
        p = propagate(ref, z0, n0, alpha, sources[:2] + [wrong], cfg, torch.Generator().manual_seed(0))
        errs[best] = float(((p.depth - depth).abs() / depth)[inner].median())
    assert errs[2] < 0.004 and errs[2] < errs[0]


def test_search_seen_skips_pixels_too_few_sources_see_and_matches_the_full_search(scene, monkeypatch):
    """``search="seen"``: only the pixels at least ``min_consistent`` sources see are searched; the full
    search (``"all"``) is the reference it is compared with."""
    ref, depth, sources = scene
    z0, n0, alpha = noisy_start(depth)
    scored = []
    costs = _Scorer.costs
    monkeypatch.setattr(_Scorer, "costs", lambda self, pix, *a: scored.append(len(pix)) or costs(self, pix, *a))

    def run(search):
        scored.clear()
        p = propagate(ref, z0, n0, alpha, sources, PropagationConfig(passes=3, search=search),
                      torch.Generator().manual_seed(0))
        return p, sum(scored)

    (full, n_full), (seen, n_seen) = run("all"), run("seen")
    assert n_seen < 0.9 * n_full                                  # the image's edges are not searched
    assert seen.valid.sum() >= 0.97 * full.valid.sum()
    both = seen.valid & full.valid
    assert ((seen.depth - full.depth).abs() / full.depth)[both].median() < 1e-4
    rel = ((seen.depth - depth).abs() / depth)[seen.valid]
    assert rel.median() < 0.004
    with pytest.raises(ConfigError, match="search"):
        PropagationConfig(search="some")


def test_neighbours_unchanged_since_tried_are_not_scored_again_and_the_planes_are_the_same(scene, monkeypatch):
    """A pixel tries a neighbour's plane again only when it changed since the pixel last tried it; trying
    every neighbour at every step (``_retry`` giving all pixels) is the reference: the same planes, costs
    and depths, with fewer pixels scored."""
    import gsrecon.splat.propagation as prop

    ref, depth, sources = scene
    z0, n0, alpha = noisy_start(depth)
    scored = []
    costs = _Scorer.costs
    monkeypatch.setattr(_Scorer, "costs", lambda self, pix, *a: scored.append(len(pix)) or costs(self, pix, *a))
    cfg = PropagationConfig(passes=3, search="seen")

    def run():
        scored.clear()
        return propagate(ref, z0, n0, alpha, sources, cfg, torch.Generator().manual_seed(0)), sum(scored)

    fast, n_fast = run()
    monkeypatch.setattr(prop, "_retry", lambda changed_at, nb, last: torch.arange(len(nb)))
    every, n_every = run()
    for a, b in ((fast.depth, every.depth), (fast.normal, every.normal), (fast.cost, every.cost),
                 (fast.valid, every.valid)):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)   # cost: NaN where a patch leaves the image
    assert n_fast < 0.95 * n_every              # 0.92 here, where most planes still move in the third pass


@pytest.mark.parametrize("search", ["all", "seen"])
def test_region_searches_only_its_pixels_and_matches_the_search_over_every_pixel(scene, monkeypatch, search):
    """``region``: only its pixels are scored and can come back valid; an all-true region is the search
    over every pixel exactly, and inside a smaller one, away from its edge, the planes are that search's."""
    ref, depth, sources = scene
    z0, n0, alpha = noisy_start(depth)
    scored = []
    costs = _Scorer.costs
    monkeypatch.setattr(_Scorer, "costs", lambda self, pix, *a: scored.append(len(pix)) or costs(self, pix, *a))
    cfg = PropagationConfig(passes=3, search=search)

    def run(region):
        scored.clear()
        return propagate(ref, z0, n0, alpha, sources, cfg, torch.Generator().manual_seed(0), region), sum(scored)

    (full, n_full), (every, _) = run(None), run(torch.ones(H, W, dtype=torch.bool))
    for a, b in ((full.depth, every.depth), (full.normal, every.normal), (full.valid, every.valid)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    region = torch.zeros(H, W, dtype=torch.bool)
    region[8:40, 16:48] = True
    part, n_part = run(region)
    assert n_part < 0.6 * n_full
    assert not part.valid[~region].any()
    core = torch.zeros_like(region)
    core[14:34, 22:42] = True                          # far_px + 1 inside the region's edge
    both = part.valid & full.valid & core
    assert both.sum() >= 0.95 * (full.valid & core).sum()
    assert ((part.depth - full.depth).abs() / full.depth)[both].median() < 1e-4
