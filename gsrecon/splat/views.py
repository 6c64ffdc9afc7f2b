"""Training views of one block from the SfM model: images (down-sampled on load), poses and
intrinsics, all shifted by the block's local origin so tensors stay small in float32."""

from __future__ import annotations

import pathlib

import numpy as np
import torch

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.rasters import read_image
from gsrecon.sfm.colmap import load_model
from gsrecon.splat.gaussians import View


def local_origin(box) -> np.ndarray:
    """A round local origin for a block box [xmin, ymin, xmax, ymax] (metres, z = 0)."""
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return np.array([round(cx), round(cy), 0.0])


def shift_viewmat(viewmat: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World->camera for a world shifted by ``-origin`` (x_local = x - origin)."""
    out = np.array(viewmat, dtype=np.float64)
    out[:3, 3] = out[:3, 3] + out[:3, :3] @ origin
    return out


def load_views(sfm_dir, names: list[str], *, images_dir=None, downscale: int = 1,
               origin=np.zeros(3), model=None) -> list[View]:
    """The registered images ``names`` of the SfM model in ``sfm_dir`` as :class:`View` s
    (``model``: the ``load_model(sfm_dir)`` pair, when the caller has read it already)."""
    import cv2

    rec, info = model or load_model(sfm_dir)
    folder = pathlib.Path(images_dir or info.get("images_dir") or "")
    if not images_dir and "images_dir" not in info:
        raise InputDataError(f"{sfm_dir}/sfm.json does not name its images folder; pass images_dir")
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    views = []
    for name in names:
        if name not in by_name:
            raise InputDataError(f"{sfm_dir}: image {name} is not registered in the model")
        im = by_name[name]
        path = folder / name
        if not path.exists():
            raise InputDataError(f"{path}: image file not found (images folder {folder})")
        rgb = read_image(path)
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise InputDataError(f"{path}: expected an RGB image, got shape {list(rgb.shape)}")
        cam = rec.cameras[im.camera_id]
        K = np.array(cam.calibration_matrix(), dtype=np.float64)
        if rgb.shape[1] != cam.width or rgb.shape[0] != cam.height:
            raise InputDataError(f"{path}: {rgb.shape[1]}x{rgb.shape[0]} px but the model's camera is "
                                 f"{cam.width}x{cam.height}")
        if downscale > 1:
            h, w = rgb.shape[0] // downscale, rgb.shape[1] // downscale
            rgb = cv2.resize(rgb[..., :3], (w, h), interpolation=cv2.INTER_AREA)
            K = K.copy()
            K[0, :] *= w / cam.width
            K[1, :] *= h / cam.height
        vm = np.eye(4)
        vm[:3, :] = np.asarray(im.cam_from_world().matrix())
        vm = shift_viewmat(vm, np.asarray(origin, dtype=np.float64))
        img = torch.from_numpy(np.ascontiguousarray(rgb[..., :3])).float() / 255.0
        views.append(View(name, img, torch.tensor(vm, dtype=torch.float32), torch.tensor(K, dtype=torch.float32)))
    return views


def block_points(sfm_dir, point_ids: list[int], origin=np.zeros(3), model=None) -> tuple[np.ndarray, np.ndarray]:
    """xyz (shifted by ``origin``) and rgb in [0, 1] of the sparse points ``point_ids``."""
    rec, _ = model or load_model(sfm_dir)
    pts = [rec.points3D[int(i)] for i in point_ids if int(i) in rec.points3D]
    if not pts:
        raise InputDataError(f"{sfm_dir}: none of the block's sparse points is in the model")
    xyz = np.array([p.xyz for p in pts]) - np.asarray(origin)
    rgb = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    return xyz, rgb
