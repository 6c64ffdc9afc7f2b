"""Point cloud accuracy and completeness against a reference (the form of Table 1 of the
splatting paper, after Knapitsch et al.'s Tanks and Temples): accuracy = distances from the
predicted points to the reference, completeness = from the reference to the prediction;
precision / recall / F-score at distance thresholds."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from gsrecon.core.errors import InputDataError
from gsrecon.core.runtime import num_threads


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
    # the distance histograms (``edges_m``, counts of ``accuracy`` and ``completeness``; the last bin holds
    # every distance beyond the last edge) and the precision/recall/F-score curve over ``threshold_m``
    histogram: dict = dataclasses.field(default_factory=dict)
    curve: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("precision", "recall", "fscore"):
            d[k] = {f"{t:g}": v for t, v in d[k].items()}
        return d


CURVE_STEP_M = 0.02       # the histogram's bin width and the curve's threshold step
CURVE_MAX_M = 1.0


def _fscore(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


def distance_summary(acc: np.ndarray, comp: np.ndarray) -> tuple[dict, dict]:
    """The histograms of the accuracy and completeness distances (bins of ``CURVE_STEP_M`` up to
    ``CURVE_MAX_M``, the last one open) and the precision/recall/F-score at every bin edge."""
    edges = np.round(np.arange(0.0, CURVE_MAX_M + CURVE_STEP_M / 2, CURVE_STEP_M), 6)
    clip = edges[-1] - CURVE_STEP_M / 2
    hist = {"edges_m": edges.tolist(),
            "accuracy": np.histogram(np.minimum(acc, clip), edges)[0].tolist(),
            "completeness": np.histogram(np.minimum(comp, clip), edges)[0].tolist()}
    acc_s, comp_s = np.sort(acc), np.sort(comp)
    t = edges[1:]
    p = np.searchsorted(acc_s, t, side="left") / max(len(acc_s), 1)
    r = np.searchsorted(comp_s, t, side="left") / max(len(comp_s), 1)
    curve = {"threshold_m": t.tolist(), "precision": p.tolist(), "recall": r.tolist(),
             "fscore": [_fscore(a, b) for a, b in zip(p, r)]}
    return hist, curve


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from every point of ``a`` to its nearest neighbour in ``b``."""
    if len(b) == 0:
        return np.full(len(a), np.inf)
    return cKDTree(b).query(a, workers=num_threads())[0]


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
    F = {t: _fscore(P[t], R[t]) for t in thresholds}
    hist, curve = distance_summary(acc, comp)
    return CloudMetrics(float(acc.mean()), float(np.median(acc)), float(comp.mean()), float(np.median(comp)),
                        P, R, F, len(pred), len(ref), n_outside, hist, curve)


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
