"""Tiled Gaussian-splatting rasterizer in pure PyTorch (CPU and CUDA alike).

Pipeline:

1. :func:`~gsrecon.splat.projection.project_gaussians` (autograd): means2d, conics, depths,
   normals per Gaussian.
2. :func:`bin_tiles` (no grad): per-axis pixel bounding boxes from the opacity-aware radius
   (lossless: every pixel with alpha >= 1/255 lies inside), one (tile, Gaussian) pair per
   touched tile, **one sort** of int64 keys ``tile * N + depth_rank``. Each tile's sorted list
   is cut into *items* of ``K`` Gaussians (padded with -1).
3. :class:`_Composite` (a custom ``autograd.Function``), vectorised over items and Gaussians.
   Items are processed *round by round*: round c holds chunk c of every tile (so no two items of
   a round share a tile), in batches bounded by ``max_batch_elems``. A per-tile-pixel
   transmittance carried from round to round keeps the front-to-back order across chunks;
   weights w = alpha T drop alpha < 1/255 and everything from the contribution that would take
   T below 1e-4; tiles whose pixels are all below 1e-4 skip their remaining rounds.
   The forward pass keeps only each item's starting transmittance [items, tile pixels]. The
   backward pass walks the rounds in reverse, recomputes alpha per item, and carries
   g . S (the upstream gradient dotted with what lies behind: later contributions and the
   background) per pixel, so nothing per (pixel, Gaussian) pair is stored.

Memory: besides the output, O(items x tile pixels) floats for the saved per-item state, plus
O(batch_items x tile pixels x K) floats of working memory, bounded by ``max_batch_elems``
(default 2^21 floats, ~8 MB per working tensor, ~25 live working tensors in backward).
Peak memory therefore grows with (pixels + tile-Gaussian pairs), never pixels x Gaussians.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from gsrecon.splat._inputs import check_inputs
from gsrecon.splat.projection import ALPHA_MAX, ALPHA_MIN, T_MIN, pixel_radii, project_gaussians
from gsrecon.splat.result import RasterResult

CHUNK_K = 32            # Gaussians per item
MAX_BATCH_ELEMS = 1 << 21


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


def _pixel_boxes(means2d, cov2d, opacities, valid, width: int, height: int):
    """Per Gaussian the pixel bounding box (u0, u1, v0, v1) of its opacity-aware radius, whether it draws
    anything, and the radius [N, 2]."""
    r = pixel_radii(cov2d, opacities)
    # pixel u is covered when |u + 0.5 - mx| <= rx
    u0 = torch.ceil(means2d[:, 0] - r[:, 0] - 0.5).clamp(0, width - 1)
    u1 = torch.floor(means2d[:, 0] + r[:, 0] - 0.5).clamp(-1, width - 1)
    v0 = torch.ceil(means2d[:, 1] - r[:, 1] - 0.5).clamp(0, height - 1)
    v1 = torch.floor(means2d[:, 1] + r[:, 1] - 0.5).clamp(-1, height - 1)
    on = valid & (r[:, 0] > 0) & (u0 <= u1) & (v0 <= v1) \
        & (means2d[:, 0] - r[:, 0] - 0.5 <= width) & (means2d[:, 1] - r[:, 1] - 0.5 <= height)
    return u0, u1, v0, v1, on, r


TILE_SIZES = (4, 8, 16)
PAIR_COST = 10.0      # one tile-Gaussian pair (binning, sort, gathers) in units of one compositing slot


@torch.no_grad()
def choose_tile_size(means2d, cov2d, opacities, valid, width: int, height: int, chunk: int = CHUNK_K,
                     sizes=TILE_SIZES) -> int:
    """The tile size of the least predicted work: compositing slots (items x tile pixels x ``chunk``) plus
    ``PAIR_COST`` per tile-Gaussian pair. The pairs per size come from each Gaussian's tile span, O(N) with no
    binning; the items from a Poisson guess of the tiles' counts: the occupied tiles n (1 - exp(-pairs / n)),
    each one item at least, else the pairs over ``chunk`` plus half an item of padding per occupied tile. Small Gaussians favour small tiles (fewer pixels evaluated per Gaussian), large ones large
    tiles (fewer pairs). ``tools/bench_rasterizer.py --tile-sizes auto,16,8,4`` compares the choice with every
    fixed size."""
    u0, u1, v0, v1, on, _ = _pixel_boxes(means2d, cov2d, opacities, valid, width, height)
    u0, u1, v0, v1 = u0[on], u1[on], v0[on], v1[on]
    best, best_cost = sizes[-1], math.inf
    for ts in sizes:
        n_tiles = math.ceil(width / ts) * math.ceil(height / ts)
        span = (torch.floor(u1 / ts) - torch.floor(u0 / ts) + 1) * (torch.floor(v1 / ts) - torch.floor(v0 / ts) + 1)
        n_pairs = float(span.sum())
        occupied = n_tiles * -math.expm1(-n_pairs / n_tiles)
        items = max(n_pairs / chunk + 0.5 * occupied, occupied)
        cost = items * ts * ts * chunk + PAIR_COST * n_pairs
        if cost < best_cost:
            best, best_cost = ts, cost
    return best


def bin_tiles(means2d: torch.Tensor, cov2d: torch.Tensor, opacities: torch.Tensor, depths: torch.Tensor,
              valid: torch.Tensor, width: int, height: int, tile_size: int, chunk: int = CHUNK_K) -> TilePlan:
    """Assign visible Gaussians to the tiles their bounding boxes touch, sorted by depth."""
    with torch.no_grad():
        dev = means2d.device
        N = means2d.shape[0]
        n_tx, n_ty = math.ceil(width / tile_size), math.ceil(height / tile_size)
        u0, u1, v0, v1, on, r = _pixel_boxes(means2d, cov2d, opacities, valid, width, height)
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
    """alpha of the (pixel, Gaussian) slots of a batch of items [B, P, K], and what backward needs."""

    def __init__(self, plan, items, means2d, conics, opacities, T_start):
        g = plan.item_gauss[items]                      # [B, K]
        self.present = g >= 0
        self.g = g.clamp_min(0)
        pix = _tile_pixels(plan, items, means2d.dtype)  # [B, P, 2]
        m = means2d[self.g]                             # [B, K, 2]
        self.dx = pix[:, :, None, 0] - m[:, None, :, 0]
        self.dy = pix[:, :, None, 1] - m[:, None, :, 1]
        a, b, c = conics[self.g].unbind(-1)             # [B, K]
        self.a, self.b, self.c = a[:, None], b[:, None], c[:, None]
        power = (self.a * self.dx).mul_(self.dx)
        power.add_((self.c * self.dy).mul_(self.dy)).mul_(-0.5)
        power.sub_((self.b * self.dx).mul_(self.dy))
        # exp of very negative numbers hits the slow denormal path (10x); such slots have
        # alpha << 1/255 and are skipped anyway, so clamping them changes nothing
        self.e = power.clamp_(min=-20.0).exp_()
        raw = self.e * opacities[self.g][:, None]
        self.use = (raw >= ALPHA_MIN) & self.present[:, None, :]
        self.free = self.use & (raw < ALPHA_MAX)        # not clamped: alpha depends on o and power
        self.alpha = raw.clamp_(max=ALPHA_MAX).mul_(self.use)
        self.one_minus = 1.0 - self.alpha
        local = torch.cumprod(self.one_minus, dim=-1)
        # T before / after each contribution, from the item's starting transmittance
        self.T_incl = local.mul_(T_start[..., None])
        self.T_excl = torch.cat([T_start[..., None], self.T_incl[..., :-1]], dim=-1)
        self.keep = (self.T_incl >= T_MIN) & self.use
        self.w = self.alpha * self.T_excl * self.keep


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
        rounds = _rounds(plan, max_elems)
        alive = torch.ones(plan.n_tiles, dtype=torch.bool, device=feats.device)
        for batches in rounds:
            for items in batches:
                items = items[alive[plan.item_tile[items]]]   # tiles whose pixels are all done are skipped
                if len(items) == 0:
                    continue
                t = plan.item_tile[items]
                Ts = T_carry[t]
                T_start[items] = Ts
                active[items] = True
                ev = _ItemEval(plan, items, means2d, conics, opacities, Ts)
                f = feats[ev.g] * ev.present[..., None]
                F_carry[t] += torch.einsum("bpk,bkf->bpf", ev.w, f)
                A_carry[t] += ev.w.sum(-1)
                T_carry[t] = ev.T_incl[..., -1]
            alive = (T_carry >= T_MIN).any(dim=1)
        out_tiles = F_carry + (1.0 - A_carry)[..., None] * bg[None, None, :]
        ctx.save_for_backward(means2d, conics, opacities, feats, bg, T_start, active, A_carry)
        ctx.plan, ctx.rounds = plan, rounds
        return _to_image(out_tiles, plan, width, height), _to_image(A_carry[..., None], plan, width, height)

    @staticmethod
    def backward(ctx, g_out, g_acc):
        means2d, conics, opacities, feats, bg, T_start, active, A_carry = ctx.saved_tensors
        plan = ctx.plan
        gO_t = _to_tiles(g_out.contiguous(), plan)                       # [T, P, F]
        gA_t = _to_tiles(g_acc.contiguous(), plan)[..., 0]               # [T, P]
        TN_t = 1.0 - A_carry
        # g . S, with S = sum of what lies behind (later contributions + T_N * background)
        gS = (gO_t * bg).sum(-1) * TN_t
        g_m = torch.zeros_like(means2d)
        g_con = torch.zeros_like(conics)
        g_o = torch.zeros_like(opacities)
        g_f = torch.zeros_like(feats)
        F = feats.shape[1]
        for batches in reversed(ctx.rounds):
            for items in batches:
                items = items[active[items]]
                if len(items) == 0:
                    continue
                t = plan.item_tile[items]
                ev = _ItemEval(plan, items, means2d, conics, opacities, T_start[items])
                f = feats[ev.g] * ev.present[..., None]                  # [B, K, F]
                gO = gO_t[t]                                             # [B, P, F]
                s = torch.einsum("bpf,bkf->bpk", gO, f)                  # g . f_k
                ws = ev.w * s
                tot = ws.sum(-1, keepdim=True)
                gSi = gS[t][..., None] + tot - torch.cumsum(ws, dim=-1)  # g . S_i
                gS[t] += tot[..., 0]
                coef = (gA_t[t] * TN_t[t])[..., None]
                grad_alpha = (ev.T_excl * s - (gSi - coef) / ev.one_minus) * ev.keep
                gi = ev.g.reshape(-1)
                g_f.index_add_(0, gi, torch.einsum("bpk,bpf->bkf", ev.w, gO).reshape(-1, F))
                free = ev.free & ev.keep
                g_pow = grad_alpha * ev.alpha * free
                go = (grad_alpha * ev.e * free).sum(1)                   # [B, K]
                gdx = g_pow * ev.dx
                gdy = g_pow * ev.dy
                ga = -0.5 * (gdx * ev.dx).sum(1)
                gb = -(gdx * ev.dy).sum(1)
                gc = -0.5 * (gdy * ev.dy).sum(1)
                sdx, sdy = gdx.sum(1), gdy.sum(1)
                gmx = ev.a[:, 0] * sdx + ev.b[:, 0] * sdy
                gmy = ev.b[:, 0] * sdx + ev.c[:, 0] * sdy
                pm = ev.present.reshape(-1, 1).to(g_m.dtype)
                g_o.index_add_(0, gi, go.reshape(-1) * pm[:, 0])
                g_con.index_add_(0, gi, torch.stack([ga, gb, gc], -1).reshape(-1, 3) * pm)
                g_m.index_add_(0, gi, torch.stack([gmx, gmy], -1).reshape(-1, 2) * pm)
        g_bg = (gO_t * TN_t[..., None]).sum(dim=(0, 1))
        return g_m, g_con, g_o, g_f, g_bg, None, None, None, None


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height, *,
              camera_model="pinhole", background=None, near=0.01, far=1e10, eps2d=0.3,
              tile_size: int | None = 16, max_batch_elems: int = MAX_BATCH_ELEMS) -> RasterResult:
    """Render N Gaussians to an image (differentiable in means, quats, scales, opacities, colors).

    Args:
        means [N, 3] world positions; quats [N, 4] (w, x, y, z), normalised here;
        scales [N, 3] linear, > 0; opacities [N] in [0, 1]; colors [N, C] (any C).
        viewmat [4, 4] world->camera (OpenCV); K [3, 3]; width, height in pixels.
        camera_model: "pinhole" or "ortho" (K maps camera-space metres to pixels).
        background: [C] colour behind the Gaussians (default 0).
        near, far: camera-space z range of the means that are drawn.
        eps2d: added to the diagonal of every Sigma2D (EWA low-pass), in px^2.
        tile_size: tile edge in pixels; None chooses it from the projected Gaussians
            (:func:`choose_tile_size`; not the default: on gsplat's garden scene it picks a size 30-90 %
            slower than 16, docs/benchmarks.md). The image does not depend on it beyond float rounding.

    Returns a :class:`RasterResult`; ``result.means2d.grad`` holds d loss / d means2d after backward.

    Raises:
        ShapeError, InputDataError (both ValueError) for wrong shapes, NaN/inf, non-positive
        scales, opacities outside [0, 1], width or height < 1.
    """
    check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model, background)
    if tile_size is not None and (not isinstance(tile_size, int) or tile_size < 1):
        raise ValueError(f"tile_size must be a positive integer or None, got {tile_size!r}")
    proj = project_gaussians(means, quats, scales, viewmat, K, camera_model, near, far, eps2d)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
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
    out, acc = _Composite.apply(means2d, proj.conics, opacities, feats, bg, plan, width, height, max_batch_elems)
    return RasterResult(color=out[..., :C], alpha=acc, depth=out[..., C:C + 1], normal=out[..., C + 1:],
                        radii=plan.radii, means2d=means2d, n_pairs=plan.n_pairs * tile_size * tile_size)
