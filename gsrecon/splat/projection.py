"""Projection of 3D Gaussians to the image plane (EWA splatting), shared by the tiled
rasterizer and the dense reference.

Conventions: OpenCV camera (+x right, +y down, +z forward), ``viewmat`` world->camera,
quaternions (w, x, y, z) normalised here, scales linear. Pixel (u, v) has its centre at
(u + 0.5, v + 0.5): ``means2d`` are continuous pixel coordinates in that convention.

* pinhole: u = fx * x / z + cx, v = fy * y / z + cy, J = d(u, v)/d(x, y, z) at the mean;
* ortho:   u = fx * x + cx,     v = fy * y + cy (``K`` maps camera-space metres to pixels).

Sigma2D = J W Sigma W^T J^T + eps2d * I with Sigma = R S S^T R^T.
"""

from __future__ import annotations

import dataclasses

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


@dataclasses.dataclass
class Projection:
    means2d: torch.Tensor   # [N, 2] pixel coordinates
    cov2d: torch.Tensor     # [N, 3] (xx, xy, yy) of Sigma2D, eps2d included
    conics: torch.Tensor    # [N, 3] (a, b, c): Sigma2D^-1 = [[a, b], [b, c]]
    depths: torch.Tensor    # [N] camera-space z of the means
    normals: torch.Tensor   # [N, 3] world-space shortest axis, facing the camera
    valid: torch.Tensor     # [N] bool: in front (near < z < far) with a positive-definite Sigma2D


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[N, 4] (w, x, y, z), any norm -> [N, 3, 3] rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(-1, 3, 3)


def project_gaussians(means, quats, scales, viewmat, K, camera_model: str, near: float, far: float,
                      eps2d: float) -> Projection:
    R_cam = viewmat[:3, :3]
    t_cam = viewmat[:3, 3]
    p = means @ R_cam.T + t_cam
    x, y, z = p.unbind(-1)
    valid = (z > near) & (z < far)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R = quat_to_rotmat(quats)
    M = R * scales[:, None, :]                      # R S
    W = R_cam[None] @ M                             # camera-space R S
    zeros = torch.zeros_like(z)
    if camera_model == "pinhole":
        zs = torch.where(valid, z, torch.ones_like(z))  # keep culled rows finite (no NaN gradients)
        J = torch.stack([fx / zs, zeros, -fx * x / (zs * zs),
                         zeros, fy / zs, -fy * y / (zs * zs)], dim=-1).reshape(-1, 2, 3)
        means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    elif camera_model == "ortho":
        ones = torch.ones_like(z)
        J = torch.stack([fx * ones, zeros, zeros, zeros, fy * ones, zeros], dim=-1).reshape(-1, 2, 3)
        means2d = torch.stack([fx * x + cx, fy * y + cy], dim=-1)
    else:
        raise ValueError(f"unknown camera_model {camera_model!r}; choose from pinhole, ortho")
    T = J @ W                                       # [N, 2, 3]
    cov = T @ T.transpose(1, 2)
    sxx = cov[:, 0, 0] + eps2d
    sxy = cov[:, 0, 1]
    syy = cov[:, 1, 1] + eps2d
    det = sxx * syy - sxy * sxy
    valid = valid & (det > 0)
    det_s = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([syy / det_s, -sxy / det_s, sxx / det_s], dim=-1)
    # normal: the rotation column of the smallest scale, turned towards the camera
    idx = scales.argmin(dim=-1)
    n = torch.gather(R, 2, idx[:, None, None].expand(-1, 3, 1)).squeeze(-1)
    if camera_model == "pinhole":
        cam_center = -R_cam.T @ t_cam
        to_cam = cam_center[None] - means
    else:
        to_cam = -R_cam[2][None].expand_as(means)
    sign = torch.where((n * to_cam).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
    return Projection(means2d, torch.stack([sxx, sxy, syy], -1), conics, z, n * sign, valid)


def pixel_radii(cov2d: torch.Tensor, opacities: torch.Tensor) -> torch.Tensor:
    """Per-axis half-extent [N, 2] (pixels) of the region where alpha can reach 1/255.

    alpha = o * exp(-m^2 / 2) >= 1/255  <=>  m^2 <= 2 ln(255 o); the ellipse m <= r has
    per-axis half-extents r * sqrt(Sigma_xx), r * sqrt(Sigma_yy). For o = 1, r = 3.33.
    Zero where o < 1/255 (the Gaussian can never contribute).
    """
    o = opacities.clamp(max=1.0)
    r2 = 2.0 * torch.log((255.0 * o).clamp_min(1.0))
    r = torch.sqrt(r2) * (1.0 + 1e-5) + 1e-6   # safety margin against float rounding at the boundary
    r = torch.where(o >= ALPHA_MIN, r, torch.zeros_like(r))
    return torch.stack([r * torch.sqrt(cov2d[:, 0]), r * torch.sqrt(cov2d[:, 2])], dim=-1)


def alpha_from_conic(d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor) -> torch.Tensor:
    """alpha = min(0.99, o exp(-1/2 d^T Sigma^-1 d)); d [..., 2] pixel centre minus mean."""
    a, b, c = conics.unbind(-1)
    dx, dy = d.unbind(-1)
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    return torch.clamp(opacities * torch.exp(power), max=ALPHA_MAX)

