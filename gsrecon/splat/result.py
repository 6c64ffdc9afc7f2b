from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class RasterResult:
    """What a rasterizer returns. Images are [H, W, k]."""

    color: torch.Tensor    # [H, W, C] (+ background * (1 - alpha))
    alpha: torch.Tensor    # [H, W, 1] accumulated opacity
    depth: torch.Tensor    # [H, W, 1] alpha-weighted camera-space z (not normalised by alpha)
    normal: torch.Tensor   # [H, W, 3] alpha-weighted world normals (shortest axes, facing the camera)
    radii: torch.Tensor    # [N, 2] int32 pixel half-extents, 0 for culled Gaussians
    means2d: torch.Tensor  # [N, 2] projected means; ``.grad`` is filled by backward (densification)
    n_pairs: int = 0       # (pixel, Gaussian) pairs evaluated, for throughput figures
