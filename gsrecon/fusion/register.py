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

from gsrecon.core.cells import cell_keys, one_per_cell
from gsrecon.core.errors import GsreconError, check_cloud
from gsrecon.core.runtime import num_threads
from gsrecon.core.similarity import Similarity, solve_similarity
from gsrecon.core.stats import distance_stats

log = logging.getLogger(__name__)
CREEP_SHARE = 0.01   # ICP out of iterations: kept when its last step moved less than this share of the threshold


class RegistrationError(GsreconError):
    """Registration failed (no overlap, ICP did not converge, RANSAC found nothing)."""


@dataclasses.dataclass(frozen=True)
class RegisterConfig:
    voxel_m: float = 0.5                  # working resolution of coarse alignment (target units)
    fpfh_radius_voxels: float = 5.0
    normal_radius_voxels: float = 2.0
    ransac_iterations: int = 200_000
    ransac_confidence: float = 0.999
    scale_search: bool = True             # coarse alignment without pairs: search the scale too
    scale_min: float = 0.5
    scale_max: float = 2.0
    scale_step: float = 1.1               # ratio between tried scales; ICP with scale refines each
    icp_method: str = "point_to_plane"    # or point_to_point
    icp_with_scale: bool = True
    icp_thresholds_m: tuple[float, ...] = (1.0, 0.3, 0.1)   # coarse-to-fine correspondence distances
    icp_max_iterations: int = 60
    icp_tolerance_m: float = 2e-4         # stop when a step moves no source point more than this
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
    cloud_to_cloud: dict | None = None   # distance_stats of registered source -> target

    def to_json(self) -> dict:
        d = self.transform.to_json()
        d.update({"coarse": {"method": self.coarse_method, **self.coarse.to_json()},
                  "fine": {"iterations": self.iterations, **self.fine.to_json()},
                  "cloud_to_cloud": self.cloud_to_cloud})
        if self.pair_residuals is not None:
            d["pairs"] = self.pair_residuals
        return d


def _check_cloud(name: str, xyz: np.ndarray) -> np.ndarray:
    return check_cloud(name, xyz, 10, "registration")


def estimate_normals(xyz: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """Open3D's normals of every point (its hybrid search: the ``max_nn`` nearest within ``radius``); the
    reference of :class:`NormalsOnDemand`."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return np.asarray(pcd.normals)


def pca_normals(xyz: np.ndarray, tree: cKDTree, idx: np.ndarray, radius: float, max_nn: int = 30,
                chunk: int = 100_000) -> np.ndarray:
    """Normals [len(idx), 3] of the points ``xyz[idx]``: the least eigenvector of the covariance of their
    ``max_nn`` nearest neighbours within ``radius`` (the point itself included, as in Open3D); (0, 0, 1)
    where fewer than three neighbours are found. The sign is arbitrary."""
    out = np.empty((len(idx), 3))
    for s in range(0, len(idx), chunk):
        d, j = tree.query(xyz[idx[s:s + chunk]], k=max_nn, distance_upper_bound=radius, workers=num_threads())
        ok = np.isfinite(d)
        count = ok.sum(axis=1)
        p = np.where(ok[..., None], xyz[np.minimum(j, len(xyz) - 1)], 0.0)
        mean = p.sum(axis=1) / np.maximum(count, 1)[:, None]
        q = np.where(ok[..., None], p - mean[:, None], 0.0)
        _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
        nrm = vec[:, :, 0]
        nrm[count < 3] = (0.0, 0.0, 1.0)
        out[s:s + chunk] = nrm
    return out


class NormalsOnDemand:
    """The normals of a target cloud's points, each estimated the first time it is indexed
    (:func:`pca_normals`): point-to-plane ICP needs only its source sample's partners, about 45 000 of the
    demo's 2.6 M dense points per iteration, not the normals of every point (:func:`estimate_normals`,
    8.5 s there)."""

    def __init__(self, xyz: np.ndarray, tree: cKDTree, radius: float, max_nn: int = 30):
        self.xyz, self.tree, self.radius, self.max_nn = xyz, tree, radius, max_nn
        self.normals = np.zeros((len(xyz), 3))
        self.known = np.zeros(len(xyz), dtype=bool)

    def __getitem__(self, j: np.ndarray) -> np.ndarray:
        new = np.unique(j[~self.known[j]])
        if len(new):
            self.normals[new] = pca_normals(self.xyz, self.tree, new, self.radius, self.max_nn)
            self.known[new] = True
        return self.normals[j]


def metrics(src: np.ndarray, tree: cKDTree, target: np.ndarray, threshold: float) -> StageMetrics:
    d, _ = tree.query(src, distance_upper_bound=threshold, workers=num_threads())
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
        target_normals: np.ndarray | None = None, rng: np.random.Generator | None = None,
        tree: cKDTree | None = None):
    """Coarse-to-fine ICP; returns (Similarity, StageMetrics, iterations). Raises RegistrationError.
    ``tree``: a ``cKDTree`` of ``target`` the caller already has."""
    rng = rng or np.random.default_rng(0)
    src = source if len(source) <= cfg.icp_max_points else source[rng.choice(len(source), cfg.icp_max_points, False)]
    tree = cKDTree(target) if tree is None else tree
    if cfg.icp_method == "point_to_plane" and target_normals is None:
        target_normals = NormalsOnDemand(target, tree, cfg.normal_radius_voxels * cfg.voxel_m)
    T = init
    total_it = 0
    for thr in cfg.icp_thresholds_m:
        converged = False
        prev_x = None
        for it in range(cfg.icp_max_iterations):
            total_it += 1
            p = T.apply(src)
            d, j = tree.query(p, distance_upper_bound=thr, workers=num_threads())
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
            log.debug("ICP thr %.3f it %d: %d pairs, |r| rms %.4f, |w| %.2e, ds %.2e, |dt| %.2e", thr, it,
                      len(r), float(np.sqrt(np.mean(r**2))), np.linalg.norm(x[:3]), ds, np.linalg.norm(x[3:6]))
            Rw = _rot(x[:3])
            step = Similarity(1.0 + ds, Rw, c + x[3:6] - (1.0 + ds) * Rw @ c)
            T = step.compose(T)
            radius = float(np.sqrt((pc**2).sum(1).max()))

            def motion(v):  # how far a step moves the farthest source point, metres
                return np.linalg.norm(v[:3]) * radius + abs(v[6] if len(v) > 6 else 0.0) * radius + np.linalg.norm(v[3:6])

            # converged: the step is negligible, or the last two steps cancel (the nearest
            # neighbours flip between two sets: a 2-cycle, its mean is the fixed point)
            if motion(x) < cfg.icp_tolerance_m or (prev_x is not None and motion(x + prev_x) < cfg.icp_tolerance_m):
                converged = True
                break
            prev_x = x
        if not converged:
            last = motion(x)
            if last > CREEP_SHARE * thr:
                raise RegistrationError(f"ICP did not converge in {cfg.icp_max_iterations} iterations at threshold "
                                        f"{thr} m (the last step moved {last * 1000:.1f} mm); raise "
                                        f"icp_max_iterations or check the overlap")
            # a creep: nearest neighbours trading places move it a fraction of a millimetre a step
            log.warning("ICP at threshold %g m still moved %.2f mm in its last of %d iterations (tolerance %.2f mm): "
                        "kept, a creep below %.0f %% of the threshold", thr, last * 1000, cfg.icp_max_iterations,
                        cfg.icp_tolerance_m * 1000, CREEP_SHARE * 100)
    m = metrics(T.apply(src), tree, target, cfg.icp_thresholds_m[-1])
    if m.fitness < 0.5 * cfg.expected_overlap:
        raise RegistrationError(f"ICP converged but only {m.fitness:.1%} of the source lies within "
                                f"{m.threshold_m} m of the target (expected overlap {cfg.expected_overlap:.0%})")
    return T, m, total_it


def _voxel_down(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """The first point of every occupied voxel, in input order."""
    return xyz[one_per_cell(cell_keys(xyz, voxel))]


def _fpfh(xyz: np.ndarray, cfg: RegisterConfig):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_voxels * cfg.voxel_m,
                                                                  max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_voxels * cfg.voxel_m, max_nn=100))
    return pcd, f


def coarse_features(source: np.ndarray, target: np.ndarray, cfg: RegisterConfig, seed: int = 0):
    """FPFH + RANSAC alignment; with ``scale_search`` the source is tried at a ladder of scales.

    Each RANSAC result is refined by a short scaled ICP (which absorbs the few per cent of scale
    between rungs) and scored by the share of source points within ``2 * voxel_m`` of the target.
    Returns (Similarity, StageMetrics). Raises RegistrationError when nothing aligns.
    """
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return _coarse_features(source, target, cfg, seed)


def _coarse_features(source, target, cfg, seed):
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    tgt = _voxel_down(target, cfg.voxel_m)
    tpcd, tf = _fpfh(tgt, cfg)
    tree = cKDTree(tgt)
    tgt_normals = np.asarray(tpcd.normals)
    c = source.mean(0)
    if cfg.scale_search:
        n = max(1, int(math.ceil(math.log(cfg.scale_max / cfg.scale_min) / math.log(cfg.scale_step)))) + 1
        scales = np.geomspace(cfg.scale_min, cfg.scale_max, n)
    else:
        scales = np.array([1.0])
    quick = dataclasses.replace(cfg, icp_thresholds_m=(2 * cfg.voxel_m, cfg.voxel_m), icp_max_iterations=30,
                                icp_max_points=5000, icp_tolerance_m=1e-3, expected_overlap=0.0)
    score_thr = 2 * cfg.voxel_m
    best = None
    for s in scales:
        pre = Similarity(float(s), np.eye(3), c - s * c)     # scale about the centroid
        src_s = _voxel_down(pre.apply(source), cfg.voxel_m)
        if len(src_s) < 10:
            continue
        spcd, sf = _fpfh(src_s, cfg)
        dist = 1.5 * cfg.voxel_m
        res = reg.registration_ransac_based_on_feature_matching(
            spcd, tpcd, sf, tf, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence))
        T = Similarity.from_matrix(res.transformation).compose(pre)
        src_v = _voxel_down(source, cfg.voxel_m / s)
        try:
            T, _, _ = icp(src_v, tgt, T, quick, tgt_normals)
        except RegistrationError:
            pass  # keep the RANSAC estimate; its score decides
        m = metrics(T.apply(src_v), tree, tgt, score_thr)
        log.debug("scale %.3f: fitness %.3f rmse %.3f", s, m.fitness, m.rmse)
        if best is None or m.fitness > best[1].fitness:
            best = (T, m)
    if best is None or best[1].fitness < 0.05:
        raise RegistrationError("automatic coarse alignment found no consistent match (FPFH + RANSAC); "
                                "give point pairs with --pairs or check that the clouds overlap")
    return best


def register(source_xyz, target_xyz, cfg: RegisterConfig = RegisterConfig(), *, pairs=None, init=None,
             target_normals=None, seed: int = 0, tree: cKDTree | None = None) -> Registration:
    """Register ``source_xyz`` onto ``target_xyz`` (both [N, 3], metres of the target frame).

    The coarse step: ``pairs`` (:class:`~gsrecon.fusion.pairs.PointPairs`), else ``init`` (a
    :class:`Similarity`, e.g. the identity for two clouds already in one CRS), else FPFH + RANSAC.
    ``tree``: a ``cKDTree`` of ``target_xyz`` the caller already has. Raises InputDataError for unusable
    clouds and RegistrationError when alignment fails.
    """
    src = _check_cloud("source", source_xyz)
    tgt = _check_cloud("target", target_xyz)
    tree = cKDTree(tgt) if tree is None else tree
    residuals = None
    if pairs is not None:
        fit = solve_similarity(pairs.source, pairs.target, names=pairs.names)
        coarse_T = fit.transform
        method = "point pairs"
        residuals = {"names": pairs.names, "error_m": fit.residuals.tolist(), "rmse_m": fit.rmse}
    elif init is not None:
        coarse_T, method = init, "given (one CRS)"
    else:
        coarse_T, _ = coarse_features(src, tgt, cfg, seed)
        method = "fpfh+ransac" + (" with scale search" if cfg.scale_search else "")
    coarse = metrics(coarse_T.apply(src), tree, tgt, cfg.icp_thresholds_m[0])
    if coarse.fitness == 0.0:
        raise RegistrationError(f"after coarse alignment ({method}) no source point lies within "
                                f"{cfg.icp_thresholds_m[0]} m of the target: the clouds do not overlap")
    T, fine, its = icp(src, tgt, coarse_T, cfg, target_normals, np.random.default_rng(seed), tree)
    if residuals is not None:
        residuals["after_icp_error_m"] = np.linalg.norm(T.apply(pairs.source) - pairs.target, axis=1).tolist()
    # cloud-to-cloud distances after registration: over all source points, and over the overlap

    d, _ = tree.query(T.apply(src), workers=num_threads())
    overlap = d <= cfg.icp_thresholds_m[-1]
    c2c = {"all": distance_stats(d), "overlap": distance_stats(d[overlap]) if overlap.any() else None}
    return Registration(T, coarse, fine, method, its, residuals, c2c)
