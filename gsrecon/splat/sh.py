"""Real spherical harmonics up to degree 3, in the basis and sign convention of 3D Gaussian
Splatting (Kerbl et al. 2023), evaluated from view directions.

``eval_sh`` returns the raw SH sum; 3DGS adds 0.5 and clamps at 0 to get a colour.
"""

from __future__ import annotations

import torch

from gsrecon.core.errors import InputDataError, ShapeError

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def sh_degree_at(iteration: int, max_degree: int, interval: int) -> int:
    """The SH degree a fit uses at ``iteration`` (1-based): raised by one every ``interval`` iterations,
    up to ``max_degree`` (the 3DGS schedule)."""
    return min(max_degree, (iteration - 1) // max(interval, 1))


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """Basis functions [..., (degree+1)^2] at unit directions ``dirs`` [..., 3]."""
    if not 0 <= degree <= 3:
        raise InputDataError(f"SH degree must be 0..3, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [C3[0] * y * (3 * xx - yy), C3[1] * xy * z, C3[2] * y * (4 * zz - xx - yy),
                C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
                C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """SH value per Gaussian and channel.

    coeffs: [N, K, C] with K >= (degree+1)^2 (extra coefficients are ignored, so a model can
    raise its degree over time); dirs: [N, 3] view directions (normalised here).
    Returns [N, C].
    """
    if coeffs.dim() != 3:
        raise ShapeError(f"coeffs must be [N, K, C], got {list(coeffs.shape)}")
    if dirs.shape != (coeffs.shape[0], 3):
        raise ShapeError(f"dirs must be [{coeffs.shape[0]}, 3], got {list(dirs.shape)}")
    k = num_sh_bases(degree)
    if coeffs.shape[1] < k:
        raise ShapeError(f"coeffs has {coeffs.shape[1]} bases, degree {degree} needs {k}")
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(degree, d)  # [N, k]
    return torch.einsum("nk,nkc->nc", basis, coeffs[:, :k])
