"""Tiled Gaussian-splatting rasterizer in pure PyTorch (CPU and CUDA alike).

Pipeline:

1. :func:`~gsrecon.splat.projection.project_gaussians` (autograd): means2d, conics, depths,
   normals per Gaussian.
2. :func:`bin_tiles` (no grad): per-axis pixel bounding boxes from the opacity-aware radius
   (lossless: every pixel with alpha >= 1/255 lies inside), one (tile, Gaussian) pair per
   touched tile, generated in depth order, then **one stable sort** by tile. Each tile's sorted
   list is cut into *items* of ``K`` Gaussians (padded with -1). The tile size is chosen per
   render by default (:func:`choose_tile_size`).
3. :class:`_Composite` (a custom ``autograd.Function``), vectorised over items and Gaussians.
   Items are processed *round by round*: round c holds chunk c of every tile (so no two items of
   a round share a tile), in batches bounded by ``max_batch_elems``. A per-tile-pixel
   transmittance carried from round to round keeps the front-to-back order across chunks;
   weights w = alpha T drop alpha < 1/255 and everything from the contribution that would take
   T below 1e-4; tiles whose pixels are all below 1e-4 skip their remaining rounds.
   Per (pixel, Gaussian) slot the work is a handful of in-place passes over reused buffers
   (:class:`_ItemEval`): the exponent is -(u^2 + v^2) with u, v affine in the pixel (the
   Cholesky factor of the conic), all u, v of a batch from one small matrix product, in
   coordinates centred on the tile.
   The forward pass keeps each item's starting transmittance [items, tile pixels] and, up to
   ``KEEP_ALPHA_MAX_SLOTS`` slots (2^24, 64 MB), every slot's alpha. The backward pass walks the rounds
   in reverse, takes the kept alphas or recomputes them per item, and carries
   g . S (the upstream gradient dotted with what lies behind: later contributions and the
   background) per pixel, so above that bound nothing per (pixel, Gaussian) pair is stored. The
   gradients of the means and conics come from six moments of d loss / d exponent over the tile's
   pixels (one matrix product), and each batch's gradients reach their Gaussians in one scatter.
   Results do not depend on the CPU thread count (:func:`_bmm`).

Memory: besides the output, O(items x tile pixels) floats for the saved per-item state (and the
kept alphas, at most 2^24 floats, when a gradient is wanted) and, in backward, O(N x (6 + features)) for
the Gaussians' gradients, plus O(batch_items x tile pixels x K) floats of working memory,
bounded by ``max_batch_elems`` (default 2^21 floats, ~8 MB per working buffer, or 2^18 on one CPU
thread: :func:`batch_elems`; about a dozen buffers reused from batch to batch).
Peak memory therefore grows with (pixels + tile-Gaussian pairs), never pixels x Gaussians.
"""

from __future__ import annotations

import math

import torch

from gsrecon.splat._inputs import check_inputs
from gsrecon.splat.projection import ALPHA_MAX, ALPHA_MIN, T_MIN, project_gaussians
from gsrecon.splat.result import RasterResult
from gsrecon.splat.tiling import TilePlan, bin_tiles, choose_tile_size

MAX_BATCH_ELEMS = 1 << 21
ONE_THREAD_BATCH_ELEMS = 1 << 18
KEEP_ALPHA_MAX_SLOTS = 1 << 24   # the forward keeps every slot's alpha for the backward up to this many (64 MB)


def batch_elems(device: torch.device) -> int:
    """The default bound on a batch's (pixel, Gaussian) slots: 2^21 (~8 MB per working buffer), or 2^18 on
    one CPU thread, where the dozen buffers of a batch then stay in the core's caches (several threads want
    the larger batches: each pass pays their start-up). Measured with ``tools/bench_rasterizer.py
    --batch-elems`` (docs/benchmarks.md). Batching never changes a bit of the result."""
    if device.type == "cpu" and torch.get_num_threads() == 1:
        return ONE_THREAD_BATCH_ELEMS
    return MAX_BATCH_ELEMS


class _Work:
    """Working buffers of one render, reused from batch to batch: a fresh multi-megabyte tensor per
    elementwise op costs more in page faults than the op itself."""

    def __init__(self, like: torch.Tensor):
        self._like = like
        self._bufs: dict = {}

    def get(self, name: str, shape, dtype=None) -> torch.Tensor:
        dtype = dtype or self._like.dtype
        n = math.prod(shape)
        buf = self._bufs.get(name)
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, dtype=dtype, device=self._like.device)
            self._bufs[name] = buf
        return buf[:n].view(shape)


class _Basis:
    """The tile's pixel centres as monomials, in coordinates centred on the tile: ``monomials64`` [6, P]
    (1, x, y, x^2, xy, y^2) in float64 for the backward's moments, and ``affine`` [1, P, 3] (1, x, y) in
    the render's dtype."""

    def __init__(self, ts: int, dtype, device):
        self.monomials64 = _monomials(ts, torch.float64, device)
        self.affine = self.monomials64[:3].t().to(dtype).contiguous()[None]


def _monomials(ts: int, dtype, device) -> torch.Tensor:
    """Pixel-centre monomials [6, P] (1, x, y, x^2, xy, y^2) in coordinates centred on the tile."""
    oy, ox = torch.meshgrid(torch.arange(ts, device=device), torch.arange(ts, device=device), indexing="ij")
    x = ox.reshape(-1).to(dtype) + 0.5 - ts / 2
    y = oy.reshape(-1).to(dtype) + 0.5 - ts / 2
    return torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], 0)


def _bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """torch.bmm, the same for any CPU thread count. A batch smaller than the thread count lets the BLAS
    split one product's sum across threads, and the result then depends on the threads (a Ray worker
    with one thread against the in-process fit with two): such products run on one thread."""
    threads = torch.get_num_threads()
    if a.device.type != "cpu" or a.shape[0] >= threads:
        return torch.bmm(a, b)
    torch.set_num_threads(1)
    try:
        return torch.bmm(a, b)
    finally:
        torch.set_num_threads(threads)


class _ItemEval:
    """The (pixel, Gaussian) slots [B, P, K] of a batch of items: alpha, transmittance and weights.

    Each Gaussian's exponent is a sum of two squares of functions affine in the pixel position
    (the Cholesky factor of its conic): -1/2 d^T Q d = -(u^2 + v^2), so one small matrix product
    gives u and v at every slot. Coordinates are centred on the item's tile, which keeps the affine
    terms as small as the pixels' distances from the Gaussian. Padding slots get log o = -inf,
    hence alpha 0, hence weight 0: no mask is needed downstream.
    """

    def __init__(self, plan, items, table, T_start, basis, work: _Work, alpha: torch.Tensor | None = None, *,
                 reuse: bool = False):
        """``alpha``: where the items' alphas [B, P, K] are computed (None: a working buffer); with ``reuse``
        it already holds them, as an earlier evaluation of the same items computed them (the forward's,
        kept for the backward)."""
        ts = plan.tile_size
        K = plan.item_gauss.shape[1]
        B, P = len(items), ts * ts
        g = plan.item_gauss.index_select(0, items)      # [B, K]
        present = g >= 0
        self.g = g.clamp_min(0)
        # one gather of every parameter: means2d (2), conics (3), opacity (1), features (F)
        row = table.index_select(0, self.g.reshape(-1)).reshape(B, K, -1)
        self.feats = row[..., 6:]
        t = plan.item_tile.index_select(0, items)
        centre = torch.stack([(t % plan.n_tx) * ts, (t // plan.n_tx) * ts], -1).to(table.dtype) + ts / 2
        self.mx = row[..., 0] - centre[:, None, 0]      # [B, K] tile-centred means
        self.my = row[..., 1] - centre[:, None, 1]
        self.a, self.b, self.c = row[..., 2], row[..., 3], row[..., 4]
        o = row[..., 5]
        self.o = torch.where(present, o, torch.ones_like(o))
        if alpha is None:
            alpha = work.get("alpha", (B, P, K))
        self.alpha = alpha if reuse else self._alpha(present, o, basis, work, alpha)
        # [T_start, 1 - alpha_1, ...] and its running product: T before (excl) and after (incl) each slot
        lead = work.get("one_minus", (B, P, K + 1))
        lead[..., 0] = T_start
        self.one_minus = torch.mul(self.alpha, -1.0, out=lead[..., 1:]).add_(1.0)
        T = torch.cumprod(lead, dim=-1, out=work.get("T", (B, P, K + 1)))
        self.T_excl, self.T_incl = T[..., :-1], T[..., 1:]
        self.keep = torch.ge(self.T_incl, T_MIN, out=work.get("keep", (B, P, K)))
        self.w = torch.mul(self.alpha, self.T_excl, out=work.get("w", (B, P, K))).mul_(self.keep)

    def _alpha(self, present, o, basis, work: _Work, out: torch.Tensor) -> torch.Tensor:
        B, P, K = out.shape
        l11 = torch.sqrt(self.a.clamp_min(1e-30))
        l21 = self.b / l11
        l22 = torch.sqrt((self.c - l21 * l21).clamp_min(0.0))
        h = math.sqrt(0.5)
        coef = work.get("coef", (B, 3, 2 * K))            # u = coef[0] + coef[1] x + coef[2] y, v likewise
        coef[:, 0, :K] = -h * (l11 * self.mx + l21 * self.my)
        coef[:, 1, :K] = h * l11
        coef[:, 2, :K] = h * l21
        coef[:, 0, K:] = -h * l22 * self.my
        coef[:, 1, K:] = 0.0
        coef[:, 2, K:] = h * l22
        uv = _bmm(basis.affine.expand(B, P, 3), coef)
        u, v = uv[..., :K], uv[..., K:]
        q = torch.mul(u, u, out=out)
        q.addcmul_(v, v)
        log_o = torch.where(present, torch.log(o), torch.full_like(o, -math.inf))
        # exp of very negative numbers hits the slow denormal path (10x); such slots have
        # alpha << 1/255 and are skipped anyway, so clamping them changes nothing
        raw = torch.sub(log_o[:, None, :], q, out=q).clamp_(min=-25.0).exp_()
        # masks are float 0/1 tensors: comparisons into bool tensors, masked_fill_ and where run
        # 10-20x slower than a float multiply here
        use = torch.ge(raw, ALPHA_MIN, out=work.get("use", (B, P, K)))
        return raw.clamp_(max=ALPHA_MAX).mul_(use)


def _rounds(plan: TilePlan, max_elems: int):
    """Item batches, round by round: round c holds chunk c of every tile (distinct tiles)."""
    P = plan.tile_size ** 2
    K = plan.item_gauss.shape[1]
    step = max(1, max_elems // (P * K))
    order = torch.argsort(plan.item_chunk, stable=True)
    counts = torch.bincount(plan.item_chunk, minlength=plan.max_items).tolist()
    rounds, start = [], 0
    for c in range(plan.max_items):
        items = order[start:start + counts[c]]
        start += counts[c]
        rounds.append([items[s:s + step] for s in range(0, len(items), step)])
    return rounds


def _to_image(tiles: torch.Tensor, plan: TilePlan, width: int, height: int) -> torch.Tensor:
    ts = plan.tile_size
    F = tiles.shape[-1]
    img = tiles.reshape(plan.n_ty, plan.n_tx, ts, ts, F).permute(0, 2, 1, 3, 4).reshape(plan.n_ty * ts,
                                                                                       plan.n_tx * ts, F)
    return img[:height, :width]


def _to_tiles(img: torch.Tensor, plan: TilePlan) -> torch.Tensor:
    ts = plan.tile_size
    H, W, F = img.shape
    full = img.new_zeros(plan.n_ty * ts, plan.n_tx * ts, F)
    full[:H, :W] = img
    return full.reshape(plan.n_ty, ts, plan.n_tx, ts, F).permute(0, 2, 1, 3, 4).reshape(plan.n_tiles, ts * ts, F)


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the binned Gaussians; backward recomputes alpha, back to front."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, bg, plan: TilePlan, width: int, height: int,
                max_elems: int):
        P = plan.tile_size ** 2
        F = feats.shape[1]
        I = plan.item_gauss.shape[0]
        T_carry = feats.new_ones(plan.n_tiles, P)
        F_carry = feats.new_zeros(plan.n_tiles, P, F)
        A_carry = feats.new_zeros(plan.n_tiles, P)
        T_start = feats.new_empty(I, P)
        active = torch.zeros(I, dtype=torch.bool, device=feats.device)
        K = plan.item_gauss.shape[1]
        # the backward recomputes alpha from the Gaussians unless the forward keeps it (small renders), in
        # the order the forward composites the items: each batch's alphas are one contiguous slice
        kept_alpha = (feats.new_empty(I, P, K) if any(ctx.needs_input_grad[:4]) and I * P * K <= KEEP_ALPHA_MAX_SLOTS
                      else None)
        starts, off = [], 0   # per round, per batch: where its alphas start in kept_alpha
        rounds = _rounds(plan, max_elems)
        alive = torch.ones(plan.n_tiles, dtype=torch.bool, device=feats.device)
        basis = _Basis(plan.tile_size, feats.dtype, feats.device)
        work = _Work(feats)
        table = torch.cat([means2d, conics, opacities[:, None], feats], 1)
        for batches in rounds:
            starts.append([])
            for items in batches:
                items = items[alive[plan.item_tile[items]]]   # tiles whose pixels are all done are skipped
                starts[-1].append(off)
                if len(items) == 0:
                    continue
                t = plan.item_tile[items]
                Ts = T_carry[t]
                T_start[items] = Ts
                active[items] = True
                ev = _ItemEval(plan, items, table, Ts, basis, work,
                               None if kept_alpha is None else kept_alpha[off:off + len(items)])
                off += len(items)
                # matrix products are laid out with the pixels last: small outputs [B, P, F] are slow
                F_carry[t] += _bmm(ev.feats.transpose(1, 2), ev.w.transpose(1, 2)).transpose(1, 2)
                A_carry[t] += ev.w.sum(-1)
                T_carry[t] = ev.T_incl[..., -1]
            alive = (T_carry >= T_MIN).any(dim=1)
        out_tiles = F_carry + (1.0 - A_carry)[..., None] * bg[None, None, :]
        ctx.save_for_backward(means2d, conics, opacities, feats, bg, T_start, active, A_carry, kept_alpha)
        ctx.plan, ctx.rounds, ctx.starts = plan, rounds, starts
        return _to_image(out_tiles, plan, width, height), _to_image(A_carry[..., None], plan, width, height)

    @staticmethod
    def backward(ctx, g_out, g_acc):
        means2d, conics, opacities, feats, bg, T_start, active, A_carry, kept_alpha = ctx.saved_tensors
        plan = ctx.plan
        gO_t = _to_tiles(g_out.contiguous(), plan)                       # [T, P, F]
        gA_t = _to_tiles(g_acc.contiguous(), plan)[..., 0]               # [T, P]
        TN_t = 1.0 - A_carry
        # g . S, with S = sum of what lies behind (later contributions + T_N * background)
        gS = (gO_t * bg).sum(-1) * TN_t
        coef_A = gA_t * TN_t              # the alpha output's share: d acc / d alpha_i = T_N / (1 - alpha_i)
        F = feats.shape[1]
        # per Gaussian: d/d means2d (2), conics (3), opacity (1) and the features (F)
        g_all = feats.new_zeros(len(opacities), 6 + F)
        basis = _Basis(plan.tile_size, feats.dtype, feats.device)
        work = _Work(feats)
        table = torch.cat([means2d, conics, opacities[:, None], feats], 1)
        for batches, starts in zip(reversed(ctx.rounds), reversed(ctx.starts)):
            for items, start in zip(batches, starts):
                items = items[active[items]]       # the items the forward composited, in its order
                if len(items) == 0:
                    continue
                t = plan.item_tile[items]
                alpha = None if kept_alpha is None else kept_alpha[start:start + len(items)]
                ev = _ItemEval(plan, items, table, T_start[items], basis, work, alpha, reuse=alpha is not None)
                B, P, K = ev.w.shape
                f = ev.feats                                             # [B, K, F]
                gO = gO_t[t]                                             # [B, P, F]
                s = _bmm(gO, f.transpose(1, 2))                                   # g . f_k
                cs = torch.cumsum(torch.mul(ev.w, s, out=work.get("ws", (B, P, K))), dim=-1,
                                  out=work.get("cs", (B, P, K)))
                tot = cs[..., -1].clone()
                # g . S_i - the alpha share, for every slot: (g.S_after_item + tot - share) - cumsum
                gS_t = gS[t]
                rest = torch.sub((gS_t + tot - coef_A[t])[..., None], cs, out=cs)
                gS[t] = gS_t + tot
                # d L / d alpha = T_excl (g . f) - (g . S_i - share) / (1 - alpha), within the stop rule
                grad_alpha = s.mul_(ev.T_excl).sub_(rest.div_(ev.one_minus)).mul_(ev.keep)
                free = torch.lt(ev.alpha, ALPHA_MAX, out=work.get("free", (B, P, K)))
                g_pow = grad_alpha.mul_(ev.alpha).mul_(free)         # d L / d power (0 where clamped or unused)
                g_f = _bmm(gO.transpose(1, 2), ev.w).transpose(1, 2)         # [B, K, F]
                # moments of d L / d power over the tile's pixels, then the chain rule per Gaussian, in
                # float64: the monomials reach (ts / 2)^2 and the moments about the Gaussian's centre are
                # differences of them (float32 would lose ~ts^2 / sigma^2 ulps there)
                f64 = torch.float64
                G1, Gx, Gy, Gxx, Gxy, Gyy = _bmm(basis.monomials64.expand(B, 6, P),
                                                 work.get("g64", (B, P, K), f64).copy_(g_pow)).unbind(1)
                mx, my = ev.mx.to(f64), ev.my.to(f64)
                sdx = Gx - mx * G1                                       # sum g dx, with dx = x - mx
                sdy = Gy - my * G1
                sxx = Gxx - 2 * mx * Gx + mx * mx * G1
                sxy = Gxy - mx * Gy - my * Gx + mx * my * G1
                syy = Gyy - 2 * my * Gy + my * my * G1
                sdx, sdy, sxx, sxy, syy, G1 = (v.to(g_pow.dtype) for v in (sdx, sdy, sxx, sxy, syy, G1))
                per_slot = torch.cat([torch.stack([ev.a * sdx + ev.b * sdy, ev.b * sdx + ev.c * sdy,
                                                   -0.5 * sxx, -sxy, -0.5 * syy, G1 / ev.o], -1), g_f], -1)
                # the batch's slots onto their Gaussians, in the walk's order whatever the batch size
                # (padding slots hold zeros and go to Gaussian 0)
                g_all.index_add_(0, ev.g.reshape(-1), per_slot.reshape(-1, 6 + F))
        g_bg = (gO_t * TN_t[..., None]).sum(dim=(0, 1))
        return g_all[:, 0:2], g_all[:, 2:5], g_all[:, 5], g_all[:, 6:], g_bg, None, None, None, None


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, *,
              camera_model="pinhole", background=None, near=0.01, far=1e10, eps2d=0.3,
              tile_size: int | None = None, max_batch_elems: int | None = None) -> RasterResult:
    """Render N Gaussians to an image (differentiable in means, quats, scales, opacities, colors).

    Args:
        means [N, 3] world positions; quats [N, 4] (w, x, y, z), normalised here;
        scales [N, 3] linear, > 0; opacities [N] in [0, 1]; colors [N, C] (any C).
        viewmat [4, 4] world->camera (OpenCV); K [3, 3]; width, height in pixels.
        camera_model: "pinhole" or "ortho" (K maps camera-space metres to pixels).
        background: [C] colour behind the Gaussians (default 0).
        near, far: camera-space z range of the means that are drawn.
        eps2d: added to the diagonal of every Sigma2D (EWA low-pass), in px^2.
        tile_size: tile edge in pixels; None (the default) chooses it from the projected Gaussians
            (:func:`choose_tile_size`, among 4, 8 and 16). The image does not depend on it beyond float rounding.
        max_batch_elems: the most (pixel, Gaussian) slots composited at once; None (the default) takes
            :func:`batch_elems` of the device and thread count. The result does not depend on it.

    Returns a :class:`RasterResult`; ``result.means2d.grad`` holds d loss / d means2d after backward.

    Raises:
        ShapeError, InputDataError (both ValueError) for wrong shapes, NaN/inf, non-positive
        scales, opacities outside [0, 1], width or height < 1.
    """
    check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model, background)
    if tile_size is not None and (not isinstance(tile_size, int) or tile_size < 1):
        raise ValueError(f"tile_size must be a positive integer or None, got {tile_size!r}")
    with torch.profiler.record_function("gsrecon.project"):
        proj = project_gaussians(means, quats, scales, viewmat, K, camera_model, near, far, eps2d)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    with torch.profiler.record_function("gsrecon.bin_tiles"):   # named in profiles (bench_rasterizer --profile)
        if tile_size is None:
            tile_size = choose_tile_size(means2d.detach(), proj.cov2d.detach(), opacities.detach(), proj.valid,
                                         width, height)
        plan = bin_tiles(means2d.detach(), proj.cov2d.detach(), opacities.detach(), proj.depths.detach(),
                         proj.valid, width, height, tile_size)
    C = colors.shape[1]
    feats = torch.cat([colors, proj.depths[:, None], proj.normals], dim=1)
    bg = torch.zeros(C + 4, dtype=feats.dtype, device=feats.device)
    if background is not None:
        bg = torch.cat([background.to(feats.dtype), bg[C:]])
    if max_batch_elems is None:
        max_batch_elems = batch_elems(feats.device)
    out, acc = _Composite.apply(means2d, proj.conics, opacities, feats, bg, plan, width, height, max_batch_elems)
    return RasterResult(color=out[..., :C], alpha=acc, depth=out[..., C:C + 1], normal=out[..., C + 1:],
                        radii=plan.radii, means2d=means2d, n_pairs=plan.n_pairs * tile_size * tile_size)
