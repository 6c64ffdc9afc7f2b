"""Point cloud accuracy and completeness against a reference (the form of Table 1 of the
splatting paper, after Knapitsch et al.'s Tanks and Temples): accuracy = distances from the
predicted points to the reference, completeness = from the reference to the prediction;
precision / recall / F-score at distance thresholds."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from gsrecon.core.errors import InputDataError


@dataclasses.dataclass
class CloudMetrics:
    accuracy_mean_m: float
    accuracy_median_m: float
    completeness_mean_m: float
    completeness_median_m: float
    precision: dict[float, float]
    recall: dict[float, float]
    fscore: dict[float, float]
    n_pred: int
    n_ref: int
    n_outside: int = 0   # predicted points left out: outside the reference's area

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("precision", "recall", "fscore"):
            d[k] = {f"{t:g}": v for t, v in d[k].items()}
        return d


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from every point of ``a`` to its nearest neighbour in ``b``."""
    if len(b) == 0:
        return np.full(len(a), np.inf)
    return cKDTree(b).query(a, workers=-1)[0]


def cloud_metrics(pred: np.ndarray, ref: np.ndarray, thresholds=(0.05, 0.2, 0.5),
                  crop_margin_m: float | None = 1.0) -> CloudMetrics:
    """Metrics of ``pred`` against ``ref``. With ``crop_margin_m``, predicted points outside the
    reference's xy bounding box (grown by the margin) are left out: the reference only covers
    its area, and points beyond it (e.g. fields around the town) are not errors."""
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    for name, x in (("predicted", pred), ("reference", ref)):
        if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
            raise InputDataError(f"{name} cloud must be a non-empty [N, 3] array, got {list(x.shape)}")
        if not np.isfinite(x).all():
            raise InputDataError(f"{name} cloud contains NaN or inf")
    n_outside = 0
    if crop_margin_m is not None:
        lo, hi = ref[:, :2].min(axis=0) - crop_margin_m, ref[:, :2].max(axis=0) + crop_margin_m
        inside = ((pred[:, :2] >= lo) & (pred[:, :2] <= hi)).all(axis=1)
        n_outside = int((~inside).sum())
        pred = pred[inside]
        if len(pred) == 0:
            raise InputDataError("no predicted point lies in the reference's area")
    acc = distances(pred, ref)
    comp = distances(ref, pred)
    P = {t: float((acc < t).mean()) for t in thresholds}
    R = {t: float((comp < t).mean()) for t in thresholds}
    F = {t: (2 * P[t] * R[t] / (P[t] + R[t]) if P[t] + R[t] > 0 else 0.0) for t in thresholds}
    return CloudMetrics(float(acc.mean()), float(np.median(acc)), float(comp.mean()), float(np.median(comp)),
                        P, R, F, len(pred), len(ref), n_outside)


def cloud_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance from each point to a triangle mesh (Open3D RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(triangles, dtype=np.int32))
    scene.add_triangles(mesh)
    q = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)
