"""Binning of projected Gaussians to square pixel tiles, and the choice of the tile size.

:func:`bin_tiles` assigns every visible Gaussian to the tiles its opacity-aware pixel box touches, front
to back within each tile, and cuts each tile's list into items of ``chunk`` Gaussians (the unit the
compositing of :mod:`gsrecon.splat.rasterizer` works on). :func:`choose_tile_size` predicts the work of
each tile size from the projected Gaussians alone, in O(N).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from gsrecon.splat.projection import T_MIN, pixel_radii

CHUNK_K = 32            # Gaussians per item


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
PAIR_COST = 7.0       # one tile-Gaussian pair (binning, sort, gathers) in units of one compositing slot
REACH = 1.4           # optical depth composited before a tile stops, in units of ln(1 / T_MIN)


@torch.no_grad()
def choose_tile_size(means2d, cov2d, opacities, valid, width: int, height: int, chunk: int = CHUNK_K,
                     sizes=TILE_SIZES) -> int:
    """The tile size of the least predicted work: compositing slots (items composited x tile pixels x
    ``chunk``) plus ``PAIR_COST`` per tile-Gaussian pair, both in O(N) with no binning.

    - Pairs per size: each Gaussian's tile span.
    - Items: a Poisson guess of the tiles' counts: the occupied tiles n (1 - exp(-pairs / n)), each one item
      at least, else the pairs over ``chunk`` plus half an item of padding per occupied tile.
    - Items composited: a tile stops once its pixels are opaque, so under heavy overdraw only the front of
      its list is composited. The share is the optical depth a pixel needs, ``REACH`` ln(1 / T_MIN), over
      the scene's mean alpha mass per pixel (sum of o 2 pi sqrt(det Sigma2D), each clipped to its box on
      the image), at most 1; at least one item per occupied tile.

    Small Gaussians favour small tiles (fewer pixels evaluated per Gaussian); large ones, and overdraw, large
    tiles (fewer pairs, most of them never composited). ``PAIR_COST`` and ``REACH`` were fitted to the timed
    scenes of ``tools/bench_rasterizer.py --tile-sizes auto,16,8,4`` (random scenes and gsplat's garden),
    which compares the choice with every fixed size."""
    u0, u1, v0, v1, on, _ = _pixel_boxes(means2d, cov2d, opacities, valid, width, height)
    u0, u1, v0, v1 = u0[on], u1[on], v0[on], v1[on]
    cov = cov2d[on]
    mass = 2 * math.pi * torch.sqrt((cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2).clamp_min(0))
    mass = torch.minimum(mass, (u1 - u0 + 1) * (v1 - v0 + 1)) * opacities[on]
    depth = float(mass.sum()) / (width * height)
    reach = min(1.0, REACH * math.log(1 / T_MIN) / depth) if depth > 0 else 1.0
    best, best_cost = sizes[-1], math.inf
    for ts in sizes:
        n_tiles = math.ceil(width / ts) * math.ceil(height / ts)
        span = (torch.floor(u1 / ts) - torch.floor(u0 / ts) + 1) * (torch.floor(v1 / ts) - torch.floor(v0 / ts) + 1)
        n_pairs = float(span.sum())
        occupied = n_tiles * -math.expm1(-n_pairs / n_tiles)
        items = max(n_pairs / chunk + 0.5 * occupied, occupied)
        composited = max(reach * items, occupied)
        cost = composited * ts * ts * chunk + PAIR_COST * n_pairs
        if cost < best_cost:
            best, best_cost = ts, cost
    return best


def bin_tiles(means2d: torch.Tensor, cov2d: torch.Tensor, opacities: torch.Tensor, depths: torch.Tensor,
              valid: torch.Tensor, width: int, height: int, tile_size: int, chunk: int = CHUNK_K) -> TilePlan:
    """Assign visible Gaussians to the tiles their bounding boxes touch, sorted by depth.

    The visible Gaussians are ordered by depth first (ties in input order), their (tile, Gaussian)
    pairs are generated in that order, and one stable sort by tile (int32 keys) puts the pairs
    tile-major with each tile's list front to back."""
    with torch.no_grad():
        dev = means2d.device
        n_tx, n_ty = math.ceil(width / tile_size), math.ceil(height / tile_size)
        u0, u1, v0, v1, on, r = _pixel_boxes(means2d, cov2d, opacities, valid, width, height)
        radii = torch.where(on[:, None], torch.ceil(r), torch.zeros_like(r)).to(torch.int32)
        idx = torch.nonzero(on).squeeze(1)
        idx = idx[torch.argsort(depths[idx], stable=True)]              # front to back
        box = torch.stack([u0, u1, v0, v1], 1).index_select(0, idx)
        tiles = torch.div(box, tile_size, rounding_mode="floor").to(torch.int32)  # tx0, tx1, ty0, ty1
        w = tiles[:, 1] - tiles[:, 0] + 1
        counts = w * (tiles[:, 3] - tiles[:, 2] + 1)
        n_pairs = int(counts.sum())
        empty = torch.zeros(0, chunk, dtype=torch.long, device=dev)
        if n_pairs == 0:
            return TilePlan(tile_size, n_tx, n_ty, empty, empty[:, 0], empty[:, 0], 0, 0, radii)
        sel = torch.repeat_interleave(torch.arange(len(idx), device=dev, dtype=torch.int32), counts,
                                      output_size=n_pairs)
        start = torch.cumsum(counts, 0, dtype=torch.int32) - counts
        # per pair: its Gaussian's (tx0, ty0, width, first pair), one gather
        per = torch.stack([tiles[:, 0], tiles[:, 2], w, start], 1).index_select(0, sel)
        off = torch.arange(n_pairs, device=dev, dtype=torch.int32) - per[:, 3]
        row = torch.div(off, per[:, 2], rounding_mode="floor")
        tile = (per[:, 1] + row) * n_tx + per[:, 0] + (off - row * per[:, 2])
        tile, order = torch.sort(tile, stable=True)                   # the one sort: by tile, depth kept
        gid = idx.index_select(0, sel.index_select(0, order))
        tile = tile.long()
        per_tile = torch.bincount(tile, minlength=n_tx * n_ty)
        items_per_tile = (per_tile + chunk - 1) // chunk
        item_start = torch.cumsum(items_per_tile, 0) - items_per_tile
        n_items = int(items_per_tile.sum())
        # pair j of the sorted list goes to slot j - (first pair of its tile) of its tile's items
        shift = item_start * chunk - (torch.cumsum(per_tile, 0) - per_tile)
        item_gauss = torch.full((n_items * chunk,), -1, dtype=torch.long, device=dev)
        item_gauss.index_copy_(0, torch.arange(n_pairs, device=dev) + shift.index_select(0, tile), gid)
        item_tile = torch.repeat_interleave(torch.arange(n_tx * n_ty, device=dev), items_per_tile,
                                            output_size=n_items)
        item_chunk = torch.arange(n_items, device=dev) - item_start.index_select(0, item_tile)
        return TilePlan(tile_size, n_tx, n_ty, item_gauss.view(n_items, chunk), item_tile, item_chunk,
                        int(items_per_tile.max()), n_pairs, radii)
