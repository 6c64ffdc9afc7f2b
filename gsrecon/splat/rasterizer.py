"""Tiled Gaussian-splatting rasterizer in pure PyTorch (CPU and CUDA alike).

Pipeline:

1. :func:`~gsrecon.splat.projection.project_gaussians` (autograd): means2d, conics, depths,
   normals per Gaussian.
2. :func:`bin_tiles` (no grad): per-axis pixel bounding boxes from the opacity-aware radius
   (lossless: every pixel with alpha >= 1/255 lies inside), one (tile, Gaussian) pair per
   touched tile, **one sort** of int64 keys ``tile * N + depth_rank``. Each tile's sorted list
   is cut into *items* of ``K`` Gaussians (padded with -1).
3. :class:`_Composite` (a custom ``autograd.Function``), vectorised over items (tiles x chunks)
   and Gaussians, processed in batches of items so peak memory is bounded:
   * pass 1: per item and pixel, the transmittance product of its K Gaussians;
     an exclusive cumulative product over the items of a tile gives each item's starting
     transmittance (front-to-back order is kept across items);
   * pass 2: weights w = alpha T (dropping alpha < 1/255 and everything from the contribution
     that would take T below 1e-4), per-item sums of w * features, scattered into tiles.
   The backward pass recomputes alpha per item (nothing per pair is stored) and uses the
   per-item starting transmittance and the per-item prefix sums saved by the forward pass.

Memory: besides the output, O(items x tile pixels x (features + 1)) floats for the saved
per-item state, plus O(batch_items x tile pixels x K) floats of working memory, bounded by
``max_batch_elems`` (default 2^22 floats, ~16 MB per working tensor, ~10 working tensors).
Peak memory therefore grows with (pixels + tile-Gaussian pairs), never pixels x Gaussians.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from gsrecon.splat._inputs import check_inputs
from gsrecon.splat.projection import ALPHA_MIN, ALPHA_MAX, T_MIN, pixel_radii, project_gaussians
from gsrecon.splat.result import RasterResult

CHUNK_K = 32            # Gaussians per item
MAX_BATCH_ELEMS = 1 << 22


@dataclasses.dataclass
class TilePlan:
    """The binning of Gaussians to tiles (no gradients)."""

    tile_size: int
    n_tx: int
    n_ty: int
    item_gauss: torch.Tensor   # [I, K] Gaussian index or -1
    item_tile: torch.Tensor    # [I] tile index (ty * n_tx + tx)
    item_chunk: torch.Tensor   # [I] chunk number within the tile
    max_items: int             # max items in one tile
    n_pairs: int               # tile-Gaussian pairs
    radii: torch.Tensor        # [N, 2] int32

    @property
    def n_tiles(self) -> int:
        return self.n_tx * self.n_ty


def bin_tiles(means2d: torch.Tensor, cov2d: torch.Tensor, opacities: torch.Tensor, depths: torch.Tensor,
              valid: torch.Tensor, width: int, height: int, tile_size: int, chunk: int = CHUNK_K) -> TilePlan:
    """Assign visible Gaussians to the tiles their bounding boxes touch, sorted by depth."""
    with torch.no_grad():
        dev = means2d.device
        N = means2d.shape[0]
        n_tx, n_ty = math.ceil(width / tile_size), math.ceil(height / tile_size)
        r = pixel_radii(cov2d, opacities)
        # pixel u is covered when |u + 0.5 - mx| <= rx
        u0 = torch.ceil(means2d[:, 0] - r[:, 0] - 0.5).clamp(0, width - 1)
        u1 = torch.floor(means2d[:, 0] + r[:, 0] - 0.5).clamp(-1, width - 1)
        v0 = torch.ceil(means2d[:, 1] - r[:, 1] - 0.5).clamp(0, height - 1)
        v1 = torch.floor(means2d[:, 1] + r[:, 1] - 0.5).clamp(-1, height - 1)
        on = valid & (r[:, 0] > 0) & (u0 <= u1) & (v0 <= v1) \
            & (means2d[:, 0] - r[:, 0] - 0.5 <= width) & (means2d[:, 1] - r[:, 1] - 0.5 <= height)
        radii = torch.where(on[:, None], torch.ceil(r), torch.zeros_like(r)).to(torch.int32)
        idx = torch.nonzero(on).squeeze(1)
        tx0 = (u0[idx] // tile_size).long()
        tx1 = (u1[idx] // tile_size).long()
        ty0 = (v0[idx] // tile_size).long()
        ty1 = (v1[idx] // tile_size).long()
        w = tx1 - tx0 + 1
        counts = w * (ty1 - ty0 + 1)
        n_pairs = int(counts.sum())
        empty = torch.zeros(0, chunk, dtype=torch.long, device=dev)
        if n_pairs == 0:
            return TilePlan(tile_size, n_tx, n_ty, empty, empty[:, 0], empty[:, 0], 0, 0, radii)
        sel = torch.repeat_interleave(torch.arange(len(idx), device=dev), counts)
        start = torch.cumsum(counts, 0) - counts
        off = torch.arange(n_pairs, device=dev) - start[sel]
        tile = (ty0[sel] + off // w[sel]) * n_tx + tx0[sel] + off % w[sel]
        gid = idx[sel]
        rank = torch.empty(N, dtype=torch.long, device=dev)
        rank[torch.argsort(depths, stable=True)] = torch.arange(N, device=dev)
        order = torch.argsort(tile * N + rank[gid])   # the one sort: by tile, then depth
        tile, gid = tile[order], gid[order]
        per_tile = torch.bincount(tile, minlength=n_tx * n_ty)
        tile_start = torch.cumsum(per_tile, 0) - per_tile
        pos = torch.arange(n_pairs, device=dev) - tile_start[tile]
        items_per_tile = (per_tile + chunk - 1) // chunk
        item_start = torch.cumsum(items_per_tile, 0) - items_per_tile
        n_items = int(items_per_tile.sum())
        item_gauss = torch.full((n_items, chunk), -1, dtype=torch.long, device=dev)
        item_gauss[item_start[tile] + pos // chunk, pos % chunk] = gid
        item_tile = torch.repeat_interleave(torch.arange(n_tx * n_ty, device=dev), items_per_tile)
        item_chunk = torch.arange(n_items, device=dev) - item_start[item_tile]
        return TilePlan(tile_size, n_tx, n_ty, item_gauss, item_tile, item_chunk, int(items_per_tile.max()),
                        n_pairs, radii)


def _tile_pixels(plan: TilePlan, items: torch.Tensor, dtype) -> torch.Tensor:
    """Pixel centres [B, P, 2] of the tiles of ``items``."""
    ts = plan.tile_size
    dev = items.device
    t = plan.item_tile[items]
    oy, ox = torch.meshgrid(torch.arange(ts, device=dev), torch.arange(ts, device=dev), indexing="ij")
    off = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1).to(dtype) + 0.5      # [P, 2]
    origin = torch.stack([(t % plan.n_tx) * ts, (t // plan.n_tx) * ts], -1).to(dtype)
    return origin[:, None, :] + off[None]


class _ItemEval:
    """alpha of the (pixel, Gaussian) slots of a batch of items, and what backward needs."""

    def __init__(self, plan, items, means2d, conics, opacities):
        g = plan.item_gauss[items]                      # [B, K]
        self.present = g >= 0
        self.g = g.clamp_min(0)
        pix = _tile_pixels(plan, items, means2d.dtype)  # [B, P, 2]
        m = means2d[self.g]                             # [B, K, 2]
        self.dx = pix[:, :, None, 0] - m[:, None, :, 0]  # [B, P, K]
        self.dy = pix[:, :, None, 1] - m[:, None, :, 1]
        a, b, c = conics[self.g].unbind(-1)             # [B, K]
        self.a, self.b, self.c = a[:, None], b[:, None], c[:, None]
        power = -0.5 * (self.a * self.dx * self.dx + self.c * self.dy * self.dy) - self.b * self.dx * self.dy
        self.e = torch.exp(power)
        raw = opacities[self.g][:, None] * self.e
        alpha = torch.clamp(raw, max=ALPHA_MAX)
        self.use = (alpha >= ALPHA_MIN) & self.present[:, None, :]
        self.free = self.use & (raw < ALPHA_MAX)        # not clamped: alpha depends on o and power
        self.alpha = torch.where(self.use, alpha, torch.zeros_like(alpha))
        self.one_minus = 1.0 - self.alpha
        T = torch.cumprod(self.one_minus, dim=-1)
        self.T_local_incl = T
        self.T_local_excl = torch.cat([torch.ones_like(T[..., :1]), T[..., :-1]], dim=-1)


def _batches(plan: TilePlan, max_elems: int):
    P = plan.tile_size ** 2
    K = plan.item_gauss.shape[1]
    step = max(1, max_elems // (P * K))
    n = plan.item_gauss.shape[0]
    dev = plan.item_gauss.device
    for s in range(0, n, step):
        yield torch.arange(s, min(n, s + step), device=dev)


def _segmented_exclusive(values: torch.Tensor, plan: TilePlan, op: str) -> torch.Tensor:
    """Per item, the cumulative product/sum over the earlier items of the same tile."""
    neutral = 1.0 if op == "prod" else 0.0
    pad = values.new_full((plan.n_tiles, plan.max_items + 1, *values.shape[1:]), neutral)
    pad[plan.item_tile, plan.item_chunk + 1] = values
    acc = torch.cumprod(pad, dim=1) if op == "prod" else torch.cumsum(pad, dim=1)
    return acc[plan.item_tile, plan.item_chunk]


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
    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, bg, plan: TilePlan, width: int, height: int,
                max_elems: int):
        P = plan.tile_size ** 2
        F = feats.shape[1]
        I = plan.item_gauss.shape[0]
        T_item = feats.new_ones(I, P)
        for items in _batches(plan, max_elems):
            ev = _ItemEval(plan, items, means2d, conics, opacities)
            T_item[items] = ev.T_local_incl[..., -1]
        T_start = _segmented_exclusive(T_item, plan, "prod")
        item_sum = feats.new_zeros(I, P, F)
        acc_item = feats.new_zeros(I, P)
        for items in _batches(plan, max_elems):
            ev = _ItemEval(plan, items, means2d, conics, opacities)
            T_excl = T_start[items][..., None] * ev.T_local_excl
            w = ev.alpha * T_excl * ((T_excl * ev.one_minus) >= T_MIN)
            item_sum[items] = torch.einsum("bpk,bkf->bpf", w, feats[ev.g] * ev.present[..., None])
            acc_item[items] = w.sum(-1)
        tiles = feats.new_zeros(plan.n_tiles, P, F)
        acc_tiles = feats.new_zeros(plan.n_tiles, P)
        if I:
            tiles.index_add_(0, plan.item_tile, item_sum)
            acc_tiles.index_add_(0, plan.item_tile, acc_item)
        P_start = _segmented_exclusive(item_sum, plan, "sum") if I else item_sum
        out_tiles = tiles + (1.0 - acc_tiles)[..., None] * bg[None, None, :]
        ctx.save_for_backward(means2d, conics, opacities, feats, bg, T_start, P_start, out_tiles, acc_tiles)
        ctx.plan, ctx.max_elems, ctx.size = plan, max_elems, (width, height)
        return _to_image(out_tiles, plan, width, height), _to_image(acc_tiles[..., None], plan, width, height)

    @staticmethod
    def backward(ctx, g_out, g_acc):
        means2d, conics, opacities, feats, bg, T_start, P_start, out_tiles, acc_tiles = ctx.saved_tensors
        plan = ctx.plan
        gO_t = _to_tiles(g_out.contiguous(), plan)                       # [T, P, F]
        gA_t = _to_tiles(g_acc.contiguous(), plan)[..., 0]               # [T, P]
        TN_t = 1.0 - acc_tiles
        g_m = torch.zeros_like(means2d)
        g_con = torch.zeros_like(conics)
        g_o = torch.zeros_like(opacities)
        g_f = torch.zeros_like(feats)
        for items in _batches(plan, ctx.max_elems):
            ev = _ItemEval(plan, items, means2d, conics, opacities)
            t = plan.item_tile[items]
            T_excl = T_start[items][..., None] * ev.T_local_excl
            keep = ((T_excl * ev.one_minus) >= T_MIN) & ev.use
            w = ev.alpha * T_excl * keep
            f = feats[ev.g] * ev.present[..., None]                      # [B, K, F]
            gO = gO_t[t]                                                 # [B, P, F]
            s = torch.einsum("bpf,bkf->bpk", gO, f)                      # g . f_k
            gP = (gO * P_start[items]).sum(-1)[..., None] + torch.cumsum(w * s, dim=-1)   # g . P_i (inclusive)
            gOO = (gO * out_tiles[t]).sum(-1)[..., None]                 # g . O
            TN = TN_t[t][..., None]
            grad_alpha = (T_excl * s - (gOO - gP) / ev.one_minus + gA_t[t][..., None] * TN / ev.one_minus) * keep
            g_f.index_add_(0, ev.g.reshape(-1), torch.einsum("bpk,bpf->bkf", w, gO).reshape(-1, feats.shape[1]))
            free = ev.free & keep
            g_pow = grad_alpha * ev.alpha * free
            go = (grad_alpha * ev.e * free).sum(1)                       # [B, K]
            ga = (g_pow * (-0.5) * ev.dx * ev.dx).sum(1)
            gb = (g_pow * (-1.0) * ev.dx * ev.dy).sum(1)
            gc = (g_pow * (-0.5) * ev.dy * ev.dy).sum(1)
            gmx = (g_pow * (ev.a * ev.dx + ev.b * ev.dy)).sum(1)
            gmy = (g_pow * (ev.b * ev.dx + ev.c * ev.dy)).sum(1)
            gi = ev.g.reshape(-1)
            pm = ev.present.reshape(-1, 1).to(g_m.dtype)
            g_o.index_add_(0, gi, go.reshape(-1) * pm[:, 0])
            g_con.index_add_(0, gi, torch.stack([ga, gb, gc], -1).reshape(-1, 3) * pm)
            g_m.index_add_(0, gi, torch.stack([gmx, gmy], -1).reshape(-1, 2) * pm)
        g_bg = (gO_t * TN_t[..., None]).sum(dim=(0, 1))
        return g_m, g_con, g_o, g_f, g_bg, None, None, None, None


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, *,
              camera_model="pinhole", background=None, near=0.01, far=1e10, eps2d=0.3,
              tile_size=16, max_batch_elems: int = MAX_BATCH_ELEMS) -> RasterResult:
    """Render N Gaussians to an image (differentiable in means, quats, scales, opacities, colors).

    Args:
        means [N, 3] world positions; quats [N, 4] (w, x, y, z), normalised here;
        scales [N, 3] linear, > 0; opacities [N] in [0, 1]; colors [N, C] (any C).
        viewmat [4, 4] world->camera (OpenCV); K [3, 3]; width, height in pixels.
        camera_model: "pinhole" or "ortho" (K maps camera-space metres to pixels).
        background: [C] colour behind the Gaussians (default 0).
        near, far: camera-space z range of the means that are drawn.
        eps2d: added to the diagonal of every Sigma2D (EWA low-pass), in px^2.
        tile_size: tile edge in pixels.

    Returns a :class:`RasterResult`; ``result.means2d.grad`` holds d loss / d means2d after backward.

    Raises:
        ShapeError, InputDataError (both ValueError) for wrong shapes, NaN/inf, non-positive
        scales, opacities outside [0, 1], width or height < 1.
    """
    check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model, background)
    if not isinstance(tile_size, int) or tile_size < 1:
        raise ValueError(f"tile_size must be a positive integer, got {tile_size!r}")
    proj = project_gaussians(means, quats, scales, viewmat, K, camera_model, near, far, eps2d)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    plan = bin_tiles(means2d.detach(), proj.cov2d.detach(), opacities.detach(), proj.depths.detach(),
                     proj.valid, width, height, tile_size)
    C = colors.shape[1]
    feats = torch.cat([colors, proj.depths[:, None], proj.normals], dim=1)
    bg = torch.zeros(C + 4, dtype=feats.dtype, device=feats.device)
    if background is not None:
        bg = torch.cat([background.to(feats.dtype), bg[C:]])
    out, acc = _Composite.apply(means2d, proj.conics, opacities, feats, bg, plan, width, height, max_batch_elems)
    return RasterResult(color=out[..., :C], alpha=acc, depth=out[..., C:C + 1], normal=out[..., C + 1:],
                        radii=plan.radii, means2d=means2d, n_pairs=plan.n_pairs * tile_size * tile_size)
