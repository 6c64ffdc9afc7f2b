"""Dense reference rasterizer: every Gaussian against every pixel, no tiling, autograd.

Plain and obviously correct, for tests and debugging; memory is O(pixels x Gaussians).
The rules are those of :func:`gsrecon.splat.rasterize` (the original 3DGS kernel):
alpha = min(0.99, o exp(-1/2 d^T Sigma2D^-1 d)); contributions with alpha < 1/255 are
skipped; Gaussians are composited front to back by the camera-space depth of their means
(ties kept in input order); a pixel stops before the contribution that would take its
transmittance below 1e-4.
"""

from __future__ import annotations

import torch

from gsrecon.splat._inputs import check_inputs
from gsrecon.splat.projection import ALPHA_MIN, T_MIN, alpha_from_conic, project_gaussians
from gsrecon.splat.result import RasterResult


def rasterize_dense(means, quats, scales, opacities, colors, viewmat, K, width, height, *,
                    camera_model="pinhole", background=None, near=0.01, far=1e10, eps2d=0.3,
                    tile_size=None) -> RasterResult:
    """Same signature and result as :func:`gsrecon.splat.rasterize` (``tile_size`` unused)."""
    check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model, background)
    proj = project_gaussians(means, quats, scales, viewmat, K, camera_model, near, far, eps2d)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    C = colors.shape[1]
    dev, dt = means.device, means.dtype
    v, u = torch.meshgrid(torch.arange(height, device=dev, dtype=dt), torch.arange(width, device=dev, dtype=dt),
                          indexing="ij")
    pix = torch.stack([u, v], dim=-1).reshape(-1, 1, 2) + 0.5             # [P, 1, 2]
    order = torch.argsort(proj.depths.detach(), stable=True)
    keep = order[proj.valid[order]]
    d = pix - means2d[keep][None]                                         # [P, N, 2]
    alpha = alpha_from_conic(d, proj.conics[keep][None], opacities[keep][None])
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    T_incl = torch.cumprod(one_minus, dim=1)
    T_excl = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], dim=1)
    w = alpha * T_excl * (T_incl >= T_MIN).to(dt)                         # [P, N]
    feats = torch.cat([colors[keep], proj.depths[keep, None], proj.normals[keep]], dim=1)
    out = w @ feats                                                       # [P, C + 4]
    acc = w.sum(dim=1, keepdim=True)
    color = out[:, :C]
    if background is not None:
        color = color + (1.0 - acc) * background[None]
    radii = torch.zeros(means.shape[0], 2, dtype=torch.int32, device=dev)
    return RasterResult(color=color.reshape(height, width, C), alpha=acc.reshape(height, width, 1),
                        depth=out[:, C:C + 1].reshape(height, width, 1),
                        normal=out[:, C + 1:].reshape(height, width, 3), radii=radii, means2d=means2d,
                        n_pairs=int(keep.numel()) * width * height)
