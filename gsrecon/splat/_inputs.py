"""Checks at the public boundary of the rasterizers: shapes, finiteness, ranges."""

from __future__ import annotations

import torch

from gsrecon.core.errors import InputDataError, ShapeError


def check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model, background):
    for name, t in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities),
                    ("colors", colors), ("viewmat", viewmat), ("K", K)):
        if not isinstance(t, torch.Tensor):
            raise InputDataError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    n = means.shape[0] if means.dim() == 2 else -1
    expected = {"means": (means, (n, 3), "[N, 3]"), "quats": (quats, (n, 4), "[N, 4]"),
                "scales": (scales, (n, 3), "[N, 3]"), "opacities": (opacities, (n,), "[N]"),
                "viewmat": (viewmat, (4, 4), "[4, 4]"), "K": (K, (3, 3), "[3, 3]")}
    for name, (t, shape, text) in expected.items():
        if n < 0 or tuple(t.shape) != shape:
            raise ShapeError(f"{name} must be {text}" + (f" with N = {n}" if n >= 0 and "N" in text else "")
                             + f", got {list(t.shape)}")
    if colors.dim() != 2 or colors.shape[0] != n or colors.shape[1] < 1:
        raise ShapeError(f"colors must be [N, C] with N = {n}, got {list(colors.shape)}")
    if background is not None and tuple(background.shape) != (colors.shape[1],):
        raise ShapeError(f"background must be [{colors.shape[1]}], got {list(background.shape)}")
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise InputDataError(f"{name} must be a positive integer, got {v!r}")
    if camera_model not in ("pinhole", "ortho"):
        raise InputDataError(f"unknown camera_model {camera_model!r}; choose from pinhole, ortho")
    with torch.no_grad():
        for name, t in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities),
                        ("colors", colors), ("viewmat", viewmat), ("K", K)):
            if t.numel() and not torch.isfinite(t).all():
                raise InputDataError(f"{name} contains NaN or inf")
        if scales.numel() and (scales <= 0).any():
            raise InputDataError("scales must be > 0 (linear scales, not log)")
        if opacities.numel() and ((opacities < 0) | (opacities > 1)).any():
            raise InputDataError("opacities must be in [0, 1]")
        if quats.numel() and (quats.norm(dim=-1) < 1e-12).any():
            raise InputDataError("quats contains a zero quaternion")
        if K[0, 0] == 0 or K[1, 1] == 0:
            raise InputDataError("K has a zero focal length")
