"""Registration of a source cloud onto a target cloud: coarse (point pairs, or FPFH + RANSAC
with a scale search) then fine (scaled point-to-plane ICP with a robust kernel).

The fine step is our own: Open3D's ICP estimates scale only point-to-point; an unscaled SfM
cloud needs scale in the point-to-plane step too. Each Gauss-Newton step linearises
p' = c + (1 + ds) R(w) (p - c) + dt around the current estimate (c = source centroid) and
solves the 7x7 normal equations of sum_i rho(n_i . (p'_i - q_i)) with Tukey weights.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from gsrecon.core.errors import GsreconError, InputDataError
from gsrecon.fusion.similarity import Similarity, solve_similarity

log = logging.getLogger(__name__)


class RegistrationError(GsreconError):
    """Registration failed (no overlap, ICP did not converge, RANSAC found nothing)."""


@dataclasses.dataclass(frozen=True)
class RegisterConfig:
    voxel_m: float = 0.25                 # working resolution of coarse alignment (target units)
    fpfh_radius_voxels: float = 5.0
    normal_radius_voxels: float = 2.0
    ransac_iterations: int = 200_000
    ransac_confidence: float = 0.999
    scale_search: bool = True             # coarse alignment without pairs: search the scale too
    scale_min: float = 0.5
    scale_max: float = 2.0
    scale_steps: int = 15
    icp_method: str = "point_to_plane"    # or point_to_point
    icp_with_scale: bool = True
    icp_thresholds_m: tuple[float, ...] = (1.0, 0.3, 0.1)   # coarse-to-fine correspondence distances
    icp_max_iterations: int = 60
    icp_tolerance: float = 1e-7           # stop when the step is below this (radians / relative)
    icp_max_points: int = 60_000          # source points used per iteration
    expected_overlap: float = 0.3         # share of source points expected to have a partner
    robust: str = "tukey"                 # tukey | none


@dataclasses.dataclass
class StageMetrics:
    rmse: float
    fitness: float  # share of source points with a correspondence within the threshold
    threshold_m: float

    def to_json(self) -> dict:
        return {"rmse": self.rmse, "fitness": self.fitness, "threshold_m": self.threshold_m}


@dataclasses.dataclass
class Registration:
    transform: Similarity
    coarse: StageMetrics
    fine: StageMetrics
    coarse_method: str
    iterations: int
    pair_residuals: dict | None = None

    def to_json(self) -> dict:
        d = self.transform.to_json()
        d.update({"coarse": {"method": self.coarse_method, **self.coarse.to_json()},
                  "fine": {"iterations": self.iterations, **self.fine.to_json()}})
        if self.pair_residuals is not None:
            d["pairs"] = self.pair_residuals
        return d


def _check_cloud(name: str, xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputDataError(f"{name} cloud must be [N, 3], got {list(xyz.shape)}")
    if len(xyz) < 10:
        raise InputDataError(f"{name} cloud has {len(xyz)} points; registration needs at least 10")
    if not np.isfinite(xyz).all():
        raise InputDataError(f"{name} cloud contains NaN or inf coordinates")
    return xyz


def estimate_normals(xyz: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return np.asarray(pcd.normals)


def metrics(src: np.ndarray, tree: cKDTree, target: np.ndarray, threshold: float) -> StageMetrics:
    d, _ = tree.query(src, distance_upper_bound=threshold)
    ok = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
    return StageMetrics(rmse, float(ok.mean()), threshold)


def _rot(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def icp(source: np.ndarray, target: np.ndarray, init: Similarity, cfg: RegisterConfig,
        target_normals: np.ndarray | None = None, rng: np.random.Generator | None = None):
    """Coarse-to-fine ICP; returns (Similarity, StageMetrics, iterations). Raises RegistrationError."""
    rng = rng or np.random.default_rng(0)
    src = source if len(source) <= cfg.icp_max_points else source[rng.choice(len(source), cfg.icp_max_points, False)]
    tree = cKDTree(target)
    if cfg.icp_method == "point_to_plane" and target_normals is None:
        target_normals = estimate_normals(target, cfg.normal_radius_voxels * cfg.voxel_m)
    T = init
    total_it = 0
    for thr in cfg.icp_thresholds_m:
        converged = False
        for it in range(cfg.icp_max_iterations):
            total_it += 1
            p = T.apply(src)
            d, j = tree.query(p, distance_upper_bound=thr)
            ok = np.isfinite(d)
            if ok.sum() < max(10, 0.02 * len(p)):
                raise RegistrationError(
                    f"ICP lost its correspondences at threshold {thr} m ({int(ok.sum())} of {len(p)} points "
                    "within reach): the clouds do not overlap after coarse alignment")
            p, q = p[ok], target[j[ok]]
            c = p.mean(0)
            pc = p - c
            if cfg.icp_method == "point_to_plane":
                n = target_normals[j[ok]]
                r = np.einsum("ij,ij->i", p - q, n)
                A = np.column_stack([np.cross(pc, n), n, np.einsum("ij,ij->i", pc, n)])
                b = -r
            else:  # point-to-point: three rows per point
                r3 = p - q
                r = np.linalg.norm(r3, axis=1)
                Ax = np.zeros((len(p), 3, 7))
                # d(p')/d(w) = -[pc]x, d/dt = I, d/d(ds) = pc
                Ax[:, 0, 1], Ax[:, 0, 2] = pc[:, 2], -pc[:, 1]
                Ax[:, 1, 0], Ax[:, 1, 2] = -pc[:, 2], pc[:, 0]
                Ax[:, 2, 0], Ax[:, 2, 1] = pc[:, 1], -pc[:, 0]
                Ax[:, :, 3:6] = np.eye(3)
                Ax[:, :, 6] = pc
                A = Ax.reshape(-1, 7)
                b = -r3.reshape(-1)
            if cfg.robust == "tukey":
                k = thr
                u = np.clip(np.abs(r) / k, 0, 1)
                w = (1 - u**2) ** 2
            else:
                w = np.ones(len(r))
            if cfg.icp_method != "point_to_plane":
                w = np.repeat(w, 3)
            if not cfg.icp_with_scale:
                A = A[:, :6]
            H = A.T @ (A * w[:, None])
            g = A.T @ (w * b)
            try:
                x = np.linalg.solve(H + 1e-9 * np.trace(H) / len(H) * np.eye(len(H)), g)
            except np.linalg.LinAlgError:
                raise RegistrationError("ICP normal equations are singular (degenerate geometry)") from None
            ds = x[6] if cfg.icp_with_scale else 0.0
            Rw = _rot(x[:3])
            step = Similarity(1.0 + ds, Rw, c + x[3:6] - (1.0 + ds) * Rw @ c)
            T = step.compose(T)
            if np.linalg.norm(x[:3]) < cfg.icp_tolerance and abs(ds) < cfg.icp_tolerance \
                    and np.linalg.norm(x[3:6]) < cfg.icp_tolerance * max(1.0, np.abs(c).max()):
                converged = True
                break
        if not converged:
            raise RegistrationError(f"ICP did not converge in {cfg.icp_max_iterations} iterations at threshold "
                                    f"{thr} m; raise icp_max_iterations or check the overlap")
    m = metrics(T.apply(src), tree, target, cfg.icp_thresholds_m[-1])
    if m.fitness < 0.5 * cfg.expected_overlap:
        raise RegistrationError(f"ICP converged but only {m.fitness:.1%} of the source lies within "
                                f"{m.threshold_m} m of the target (expected overlap {cfg.expected_overlap:.0%})")
    return T, m, total_it


def _voxel_down(xyz: np.ndarray, voxel: float) -> np.ndarray:
    key = np.floor(xyz / voxel).astype(np.int64)
    _, idx = np.unique(key, axis=0, return_index=True)
    return xyz[np.sort(idx)]


def _fpfh(xyz: np.ndarray, cfg: RegisterConfig):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_voxels * cfg.voxel_m,
                                                                  max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_voxels * cfg.voxel_m, max_nn=100))
    return pcd, f


def coarse_features(source: np.ndarray, target: np.ndarray, cfg: RegisterConfig, seed: int = 0):
    """FPFH + RANSAC alignment; with ``scale_search`` the source is tried at several scales.

    Returns (Similarity, StageMetrics). Raises RegistrationError when nothing aligns.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    tgt = _voxel_down(target, cfg.voxel_m)
    tpcd, tf = _fpfh(tgt, cfg)
    tree = cKDTree(tgt)
    c = source.mean(0)
    scales = np.geomspace(cfg.scale_min, cfg.scale_max, cfg.scale_steps) if cfg.scale_search else np.array([1.0])
    best = None
    for s in scales:
        pre = Similarity(float(s), np.eye(3), c - s * c)     # scale about the centroid
        src = _voxel_down(pre.apply(source), cfg.voxel_m)
        if len(src) < 10:
            continue
        spcd, sf = _fpfh(src, cfg)
        dist = 1.5 * cfg.voxel_m
        res = reg.registration_ransac_based_on_feature_matching(
            spcd, tpcd, sf, tf, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence))
        T = Similarity.from_matrix(res.transformation).compose(pre)
        m = metrics(T.apply(_voxel_down(source, cfg.voxel_m / s)), tree, tgt, dist)
        log.debug("scale %.3f: fitness %.3f rmse %.3f", s, m.fitness, m.rmse)
        if best is None or m.fitness > best[1].fitness:
            best = (T, m)
    if best is None or best[1].fitness < 0.05:
        raise RegistrationError("automatic coarse alignment found no consistent match (FPFH + RANSAC); "
                                "give point pairs with --pairs or check that the clouds overlap")
    return best


def register(source_xyz, target_xyz, cfg: RegisterConfig = RegisterConfig(), *, pairs=None,
             target_normals=None, seed: int = 0) -> Registration:
    """Register ``source_xyz`` onto ``target_xyz`` (both [N, 3], metres of the target frame).

    ``pairs``: optional :class:`~gsrecon.fusion.pairs.PointPairs` for the coarse step.
    Raises InputDataError for unusable clouds and RegistrationError when alignment fails.
    """
    src = _check_cloud("source", source_xyz)
    tgt = _check_cloud("target", target_xyz)
    tree = cKDTree(tgt)
    residuals = None
    if pairs is not None:
        fit = solve_similarity(pairs.source, pairs.target, names=pairs.names)
        coarse_T = fit.transform
        method = "point pairs"
        residuals = {"names": pairs.names, "error_m": fit.residuals.tolist(), "rmse_m": fit.rmse}
    else:
        coarse_T, _ = coarse_features(src, tgt, cfg, seed)
        method = "fpfh+ransac" + (" with scale search" if cfg.scale_search else "")
    coarse = metrics(coarse_T.apply(src), tree, tgt, cfg.icp_thresholds_m[0])
    if coarse.fitness == 0.0:
        raise RegistrationError(f"after coarse alignment ({method}) no source point lies within "
                                f"{cfg.icp_thresholds_m[0]} m of the target: the clouds do not overlap")
    T, fine, its = icp(src, tgt, coarse_T, cfg, target_normals, np.random.default_rng(seed))
    if residuals is not None:
        residuals["after_icp_error_m"] = np.linalg.norm(T.apply(pairs.source) - pairs.target, axis=1).tolist()
    return Registration(T, coarse, fine, method, its, residuals)
