"""Ground control points for absolute orientation: :func:`triangulate_gcps` places each target of a
``gcp_list.txt`` (read by :mod:`gsrecon.core.io.gcps`) in the model frame from its observations in the
registered images (a mark in a photo with lens distortion moved to its pinhole pixel; linear triangulation,
then observations more than ``max_error_px`` off are dropped and it is triangulated again);
:func:`gcp_similarity` fits the 7-parameter similarity from model to survey with the one solver of
:mod:`gsrecon.core.similarity`, and measures each target left out of the fit (the honest check of how well
the model is placed: the fit's own residuals flatter it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.gcps import ControlPoint
from gsrecon.core.similarity import solve_similarity
from gsrecon.sfm.camera import pinhole_pixel


def _projections(rec) -> dict[str, tuple[np.ndarray, object]]:
    """The 3x4 pinhole projection matrix (pixels, COLMAP's convention) and the camera of each registered
    image, by name."""
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            cam = rec.cameras[im.camera_id]
            out[im.name] = (cam.calibration_matrix() @ im.cam_from_world().matrix()[:3, :4], cam)
    return out


def triangulate(P: list[np.ndarray], uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from its pixels ``uv`` [n, 2] in views ``P``."""
    rows = []
    for Pi, (u, v) in zip(P, uv):
        rows.append(u * Pi[2] - Pi[0])
        rows.append(v * Pi[2] - Pi[1])
    A = np.asarray(rows)
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


def reprojection_px(P: list[np.ndarray], uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    h = np.array([Pi @ np.r_[X, 1.0] for Pi in P])
    return np.linalg.norm(h[:, :2] / h[:, 2:3] - uv, axis=1)


@dataclasses.dataclass
class PlacedPoint:
    name: str
    model_xyz: np.ndarray
    survey_xyz: np.ndarray
    n_observations: int
    rms_px: float


def triangulate_gcps(rec, points: dict[str, ControlPoint], *, max_error_px: float = 4.0,
                     min_views: int = 2) -> tuple[list[PlacedPoint], dict[str, str]]:
    """Each control point in the model frame from its observations in registered images: (placed points,
    why each other point was left out). Observations farther than ``max_error_px`` from the first
    triangulation are dropped (a wrong click) and the point triangulated again from the rest."""
    proj = _projections(rec)
    placed, skipped = [], {}
    for cp in points.values():
        obs = [(proj[name][0], pinhole_pixel(proj[name][1], u, v)) for name, u, v in cp.observations if name in proj]
        if len(obs) < min_views:
            skipped[cp.name] = f"seen in {len(obs)} registered image(s), {min_views} needed"
            continue
        P, uv = [o[0] for o in obs], np.array([o[1] for o in obs])
        X = triangulate(P, uv)
        err = reprojection_px(P, uv, X)
        keep = err <= max(max_error_px, np.median(err))   # never drops more than half on the first pass
        if keep.sum() < min_views:
            skipped[cp.name] = f"observations disagree (reprojection errors {np.round(err, 1).tolist()} px)"
            continue
        if not keep.all():
            P, uv = [p for p, k in zip(P, keep) if k], uv[keep]
            X = triangulate(P, uv)
            err = reprojection_px(P, uv, X)
        if err.max() > max_error_px:
            skipped[cp.name] = f"observations disagree (reprojection errors {np.round(err, 1).tolist()} px)"
            continue
        placed.append(PlacedPoint(cp.name, X, cp.xyz.copy(), len(P), float(np.sqrt(np.mean(err ** 2)))))
    return placed, skipped


@dataclasses.dataclass
class GcpFit:
    fit: object                           # SimilarityFit (model -> survey)
    residuals_m: dict                     # name -> |fitted - surveyed| with every point in the fit
    check_m: dict                         # name -> |fitted - surveyed| with that point left out of the fit

    @property
    def check_rmse_m(self) -> float | None:
        v = [e for e in self.check_m.values() if e is not None]
        return float(np.sqrt(np.mean(np.square(v)))) if v else None


def gcp_similarity(placed: list[PlacedPoint]) -> GcpFit:
    """The similarity model -> survey through the placed points (>= 3), each point's residual, and each
    point's error when it is left out of the fit (with >= 4 points: 3 must remain)."""
    src = np.array([p.model_xyz for p in placed])
    dst = np.array([p.survey_xyz for p in placed])
    names = [p.name for p in placed]
    fit = solve_similarity(src, dst, names=names)
    res = fit.residuals
    check: dict[str, float | None] = {}
    for i, name in enumerate(names):
        if len(placed) < 4:
            check[name] = None
            continue
        rest = np.arange(len(placed)) != i
        try:
            loo = solve_similarity(src[rest], dst[rest], names=[n for n, r in zip(names, rest) if r])
        except InputDataError:            # the others alone are collinear
            check[name] = None
            continue
        check[name] = float(np.linalg.norm(loo.transform.apply(src[i:i + 1])[0] - dst[i]))
    return GcpFit(fit, {n: float(r) for n, r in zip(names, res)}, check)
