"""Losses of per-block training (splatting paper, section 2.2):

L = (1 - lambda) L1 + lambda (1 - SSIM) + beta L_normal + gamma L_scale

* SSIM from kornia (11 x 11 Gaussian window);
* L_normal: the rendered normal against a target normal (the propagated one of GaussianPro, or
  the normal of the rendered depth before the first propagation), L1 plus the angular term
  1 - cos, on pixels the scene covers;
* L_scale: the smallest scale of every Gaussian, driven towards zero so it becomes a flat disc.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two [H, W, C] images in [0, 1] (kornia, 11 x 11 window)."""
    import kornia

    a = pred.permute(2, 0, 1)[None]
    b = target.permute(2, 0, 1)[None]
    return kornia.metrics.ssim(a, b, window_size=11, padding="same").mean()


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((pred.clamp(0, 1) - target) ** 2).mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, lambda_ssim: float = 0.2) -> torch.Tensor:
    return (1 - lambda_ssim) * (pred - target).abs().mean() + lambda_ssim * (1 - ssim(pred, target))


def expected_depth(depth: torch.Tensor, alpha: torch.Tensor, min_alpha: float = 1e-3) -> torch.Tensor:
    """Alpha-normalised camera-space depth [H, W, 1] (0 where nothing was drawn)."""
    return torch.where(alpha > min_alpha, depth / alpha.clamp_min(min_alpha), torch.zeros_like(depth))


def depth_to_points(depth: torch.Tensor, K: torch.Tensor, camera_model: str = "pinhole") -> torch.Tensor:
    """Camera-space points [H, W, 3] of a depth map [H, W, 1] (pixel centres at u + 0.5)."""
    H, W = depth.shape[:2]
    kw = dict(dtype=depth.dtype, device=depth.device)
    v, u = torch.meshgrid(torch.arange(H, **kw) + 0.5, torch.arange(W, **kw) + 0.5, indexing="ij")
    z = depth[..., 0]
    if camera_model == "ortho":
        x = (u - K[0, 2]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
    else:
        x = (u - K[0, 2]) / K[0, 0] * z
        y = (v - K[1, 2]) / K[1, 1] * z
    return torch.stack([x, y, z], dim=-1)


def depth_normals(depth: torch.Tensor, K: torch.Tensor, viewmat: torch.Tensor,
                  camera_model: str = "pinhole") -> tuple[torch.Tensor, torch.Tensor]:
    """World-space unit normals [H, W, 3] of a depth map from central differences of its
    back-projected points, turned towards the camera, and a validity mask [H, W, 1]."""
    P = depth_to_points(depth, K, camera_model)
    dx = torch.zeros_like(P)
    dy = torch.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    valid = (norm > 1e-12) & (depth > 0)
    valid[:, [0, -1]] = False
    valid[[0, -1], :] = False
    n = n / norm.clamp_min(1e-12)
    # face the camera: camera-space view ray is +z for ortho, the point itself for pinhole
    ray = P if camera_model == "pinhole" else torch.zeros_like(P) + torch.tensor([0.0, 0.0, 1.0], device=P.device)
    n = torch.where((n * ray).sum(-1, keepdim=True) > 0, -n, n)
    n_world = n @ viewmat[:3, :3]          # R^T n, row-vector form
    return n_world, valid


def normal_loss(rendered: torch.Tensor, alpha: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                min_alpha: float = 0.5) -> torch.Tensor:
    """L1 + (1 - cos) between the alpha-normalised rendered normal and ``target`` (both world)."""
    m = (valid & (alpha > min_alpha))[..., 0]
    if not m.any():
        return rendered.sum() * 0.0
    n = F.normalize(rendered[m], dim=-1)
    t = target[m].detach()
    return (n - t).abs().sum(-1).mean() + (1 - (n * t).sum(-1)).mean()


def scale_loss(scales: torch.Tensor) -> torch.Tensor:
    """Mean smallest scale (metres): flattens Gaussians into discs."""
    return scales.min(dim=-1).values.mean()
