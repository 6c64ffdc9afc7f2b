"""The trainable Gaussian scene: raw parameters, their activations, initialisation from sparse
points, rendering of one view, and the 3DGS PLY layout on disk.

Raw parameters (what the optimiser sees): ``means`` [N, 3] metres (local frame), ``log_scales``
[N, 3], ``quats`` [N, 4] (w, x, y, z, any norm), ``opacity_logits`` [N], ``sh_dc`` [N, 1, 3]
and ``sh_rest`` [N, B - 1, 3] for B = (max_degree + 1)^2 SH bases. Colour is
``max(0, eval_sh + 0.5)`` as in 3DGS, so ``sh_dc = (rgb - 0.5) / C0``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import atomic_path
from gsrecon.splat.rasterizer import rasterize
from gsrecon.splat.result import RasterResult
from gsrecon.splat.sh import C0, eval_sh, num_sh_bases

PARAM_NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")


@dataclasses.dataclass
class View:
    """One training image with its camera (OpenCV, world->camera ``viewmat``)."""

    name: str
    image: torch.Tensor      # [H, W, 3] float in [0, 1]
    viewmat: torch.Tensor    # [4, 4]
    K: torch.Tensor          # [3, 3] at the image's resolution
    camera_model: str = "pinhole"

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    def to(self, device) -> "View":
        """This view with its tensors on ``device``."""
        return dataclasses.replace(self, image=self.image.to(device), viewmat=self.viewmat.to(device),
                                   K=self.K.to(device))

    @property
    def center(self) -> torch.Tensor:
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    return (rgb - 0.5) / C0


def sh_dc_to_rgb(sh_dc: torch.Tensor) -> torch.Tensor:
    return (sh_dc * C0 + 0.5).clamp(0.0, 1.0)


def knn_spacing(xyz: np.ndarray, k: int = 3) -> np.ndarray:
    """Mean distance to the ``k`` nearest other points (initial Gaussian size)."""
    from scipy.spatial import cKDTree

    if len(xyz) < 2:
        return np.ones(len(xyz))
    k = min(k, len(xyz) - 1)
    d, _ = cKDTree(xyz).query(xyz, k=k + 1)
    return np.maximum(d[:, 1:].mean(axis=1), 1e-4)


class Gaussians(torch.nn.Module):
    """A set of 3D Gaussians with SH colour, trainable as ``torch.nn.Parameter`` s."""

    def __init__(self, means, log_scales, quats, opacity_logits, sh_dc, sh_rest, max_sh_degree: int):
        super().__init__()
        self.max_sh_degree = int(max_sh_degree)
        for name, value in zip(PARAM_NAMES, (means, log_scales, quats, opacity_logits, sh_dc, sh_rest)):
            setattr(self, name, torch.nn.Parameter(torch.as_tensor(value, dtype=torch.float32).contiguous()))

    @classmethod
    def from_points(cls, xyz, rgb, *, max_sh_degree: int = 3, init_opacity: float = 0.1,
                    scale_factor: float = 1.0) -> "Gaussians":
        """Isotropic Gaussians at ``xyz`` [N, 3] with colour ``rgb`` [N, 3] in [0, 1]; the size of
        each is the mean distance to its three nearest neighbours times ``scale_factor``, at most
        three times the median of those distances (isolated points do not become huge blobs)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        rgb = np.asarray(rgb, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
            raise InputDataError(f"Gaussians need [N, 3] points with N >= 1, got shape {list(xyz.shape)}")
        if rgb.shape != xyz.shape:
            raise InputDataError(f"colours must be [N, 3] like the points, got {list(rgb.shape)}")
        if not (np.isfinite(xyz).all() and np.isfinite(rgb).all()):
            raise InputDataError("points or colours contain NaN or inf")
        n = len(xyz)
        spacing = knn_spacing(xyz)
        s = np.log(np.minimum(spacing, 3.0 * np.median(spacing)) * scale_factor)
        quats = np.zeros((n, 4))
        quats[:, 0] = 1.0
        o = min(max(init_opacity, 1e-4), 1 - 1e-4)
        rest = np.zeros((n, num_sh_bases(max_sh_degree) - 1, 3))
        return cls(xyz, np.repeat(s[:, None], 3, axis=1), quats, np.full(n, math.log(o / (1 - o))),
                   rgb_to_sh_dc(torch.as_tensor(rgb))[:, None, :], rest, max_sh_degree)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    # activations
    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def rgb(self) -> torch.Tensor:
        """Base colour (SH DC term) in [0, 1], [N, 3]."""
        return sh_dc_to_rgb(self.sh_dc[:, 0])

    def colors(self, view: View | None, degree: int) -> torch.Tensor:
        """View-dependent colour [N, 3] up to SH ``degree`` (0 = the DC term only)."""
        degree = min(degree, self.max_sh_degree)
        if degree == 0 or view is None:
            return torch.clamp(self.sh_dc[:, 0] * C0 + 0.5, min=0.0)
        coeffs = torch.cat([self.sh_dc, self.sh_rest[:, :num_sh_bases(degree) - 1]], dim=1)
        if view.camera_model == "pinhole":
            dirs = self.means - view.center[None]
        else:
            dirs = view.viewmat[2, :3][None].expand_as(self.means)
        return torch.clamp(eval_sh(degree, coeffs, dirs) + 0.5, min=0.0)

    def render(self, view: View, *, sh_degree: int = 0, background=None, tile_size: int | None = None,
               width: int | None = None, height: int | None = None, K=None) -> RasterResult:
        return rasterize(self.means, self.quats, self.scales, self.opacities, self.colors(view, sh_degree),
                         view.viewmat, view.K if K is None else K, width or view.width, height or view.height,
                         camera_model=view.camera_model, background=background, tile_size=tile_size)

    # disk
    def to_ply(self, path, *, origin=(0.0, 0.0, 0.0)) -> None:
        """3DGS PLY layout (x y z nx ny nz f_dc_* f_rest_* opacity scale_* rot_*), raw parameters;
        positions shifted back by ``origin`` to the georeferenced frame (float64 on disk)."""
        from plyfile import PlyData, PlyElement

        with torch.no_grad():
            xyz = self.means.double().cpu().numpy() + np.asarray(origin, dtype=np.float64)
            dc = self.sh_dc.cpu().numpy().reshape(len(self), -1)
            # 3DGS stores f_rest channel-major: [N, 3, B-1] flattened
            rest = self.sh_rest.transpose(1, 2).cpu().numpy().reshape(len(self), -1)
            cols = ([("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
                    + [(f"n{a}", np.zeros(len(self))) for a in "xyz"]
                    + [(f"f_dc_{i}", dc[:, i]) for i in range(3)]
                    + [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
                    + [("opacity", self.opacity_logits.cpu().numpy())]
                    + [(f"scale_{i}", self.log_scales[:, i].cpu().numpy()) for i in range(3)]
                    + [(f"rot_{i}", self.quats[:, i].cpu().numpy()) for i in range(4)])
        dtype = [(k, "f8" if k in "xyz" else "f4") for k, _ in cols]
        arr = np.empty(len(self), dtype=dtype)
        for k, v in cols:
            arr[k] = v
        with atomic_path(path) as tmp:
            PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp))

    @classmethod
    def from_ply(cls, path, *, origin=(0.0, 0.0, 0.0)) -> "Gaussians":
        from plyfile import PlyData

        v = PlyData.read(str(path))["vertex"]
        names = v.data.dtype.names
        need = ["x", "y", "z", "f_dc_0", "opacity", "scale_0", "rot_0"]
        missing = [k for k in need if k not in names]
        if missing:
            raise InputDataError(f"{path}: not a Gaussian PLY (missing {', '.join(missing)})")
        n = len(v.data)
        xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64) - np.asarray(origin)
        n_rest = sum(1 for k in names if k.startswith("f_rest_"))
        degree = int(round(math.sqrt(n_rest // 3 + 1))) - 1
        rest = np.stack([v[f"f_rest_{i}"] for i in range(n_rest)], 1) if n_rest else np.zeros((n, 0))
        rest = rest.reshape(n, 3, -1).transpose(0, 2, 1)
        return cls(xyz, np.stack([v[f"scale_{i}"] for i in range(3)], 1), np.stack([v[f"rot_{i}"] for i in range(4)], 1),
                   np.asarray(v["opacity"]), np.stack([v[f"f_dc_{i}"] for i in range(3)], 1)[:, None, :], rest,
                   max(degree, 0))
