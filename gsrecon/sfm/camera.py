"""The SfM camera: which COLMAP camera model (:func:`camera_model`), its starting parameters
(:func:`camera_params`), and for a camera with lens distortion the pinhole model and images every later stage
reads (:func:`undistort`), and where a pixel of a photo as taken lies in that pinhole image
(:func:`pinhole_pixel`)."""

from __future__ import annotations

import pathlib
import shutil

import numpy as np

from gsrecon.core.runtime import num_threads

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def camera_model(cfg, known: dict | None) -> str:
    """The COLMAP camera model SfM uses: ``cfg.camera_model`` (an :class:`~gsrecon.sfm.colmap.SfmConfig`), or for
    ``auto`` PINHOLE where ``cameras.json`` gives the intrinsics (and they are used), else OPENCV."""
    if cfg.camera_model != "auto":
        return cfg.camera_model
    return "PINHOLE" if known is not None and cfg.use_known_intrinsics else "OPENCV"


def camera_params(model: str, f: float, width: int, height: int) -> tuple:
    """COLMAP's parameter list of ``model`` with focal length ``f``, the principal point at the centre and
    no distortion."""
    cx, cy = width / 2, height / 2
    return {"PINHOLE": (f, f, cx, cy), "SIMPLE_PINHOLE": (f, cx, cy), "SIMPLE_RADIAL": (f, cx, cy, 0.0),
            "OPENCV": (f, f, cx, cy, 0.0, 0.0, 0.0, 0.0)}[model]


def undistort(rec, images_dir: pathlib.Path, work: pathlib.Path):
    """The pinhole model and images of ``rec`` (a camera with distortion): ``work/images`` and the model
    returned (written by the caller to ``sparse/``), the model as taken in ``work/sparse_distorted``.
    COLMAP's undistorter crops each image to the pixels every ray of the new camera sees (no blank border)."""
    import pycolmap

    taken = work / "sparse_distorted"
    taken.mkdir(parents=True, exist_ok=True)
    rec.write(str(taken))
    tmp = work / "undistort"
    pycolmap.undistort_images(str(tmp), str(taken), str(images_dir), num_threads=num_threads())
    (tmp / "images").rename(work / "images")
    out = pycolmap.Reconstruction(str(tmp / "sparse"))
    shutil.rmtree(tmp)
    return out


def pinhole_pixel(cam, u: float, v: float) -> tuple[float, float]:
    """A pixel of a photo taken with ``cam`` (a pycolmap camera) where its pinhole camera (the same focal length
    and principal point, no distortion) sees that ray; the pixel itself for a pinhole camera."""
    if cam.model.name in PINHOLE_MODELS:
        return u, v
    x, y = np.asarray(cam.cam_from_img(np.array([[u, v]], dtype=np.float64)))[0][:2]
    K = cam.calibration_matrix()
    return float(K[0, 0] * x + K[0, 1] * y + K[0, 2]), float(K[1, 1] * y + K[1, 2])
