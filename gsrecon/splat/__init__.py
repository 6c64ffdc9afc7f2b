"""Gaussian splatting in pure PyTorch: projection, tiled rasterizer, dense reference, SH.

Conventions: OpenCV cameras (+x right, +y down, +z forward), ``viewmat`` world->camera,
quaternions (w, x, y, z), linear scales, pixel (u, v) centred at (u + 0.5, v + 0.5).

The names below are imported when first used (:func:`gsrecon.core.lazy.package_face`): the configs of
:mod:`gsrecon.splat.config` are read without torch.
"""

from gsrecon.core.lazy import package_face

__all__ = ["RasterResult", "bin_tiles", "eval_sh", "num_sh_bases", "rasterize", "rasterize_dense"]
__getattr__, __dir__ = package_face(__name__, {
    "RasterResult": "result", "bin_tiles": "tiling", "eval_sh": "sh", "num_sh_bases": "sh",
    "rasterize": "rasterizer", "rasterize_dense": "reference"})
