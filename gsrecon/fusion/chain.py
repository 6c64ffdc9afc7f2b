"""The fusion stage: a terrestrial scan registered onto the UAV cloud (or airborne lidar), the two fused,
and the fused cloud meshed.

Registration starts from the homonymous point pairs when there are any; else, when both clouds name one
CRS, from where the scan lies (ICP only: a georeferenced scan is off by its GNSS error, not by an unknown
pose); else from FPFH + RANSAC features with a scale search.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from gsrecon.core.crs import same_crs
from gsrecon.core.errors import check_cloud
from gsrecon.core.io.clouds import PointCloud
from gsrecon.core.runtime import num_threads
from gsrecon.core.similarity import Similarity
from gsrecon.fusion.fuse import FuseConfig, FuseResult, fuse
from gsrecon.fusion.mesh import MeshConfig, MeshResult, mesh_cloud
from gsrecon.fusion.register import RegisterConfig, Registration, register


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    register: RegisterConfig = RegisterConfig()
    fuse: FuseConfig = FuseConfig()
    mesh: MeshConfig = MeshConfig()
    mesh_format: Literal["ply", "obj", "stl"] = "ply"


@dataclasses.dataclass
class FusionResult:
    registration: Registration
    registered: PointCloud      # the scan in the UAV cloud's frame
    fused: FuseResult
    mesh: MeshResult


def spacing_aware(cfg: RegisterConfig, target_xyz, seed: int = 0, tree=None) -> RegisterConfig:
    """ICP correspondence distances no finer than twice the target's point spacing: a sparse airborne cloud
    (0.5-1 m between points) has no partner within 0.1 m of a scan point even when the two are aligned.
    ``tree``: a ``cKDTree`` of ``target_xyz`` the caller already has."""
    import numpy as np
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    xyz = np.asarray(target_xyz)
    sample = xyz if len(xyz) <= 20_000 else xyz[rng.choice(len(xyz), 20_000, replace=False)]
    tree = cKDTree(xyz) if tree is None else tree
    spacing = float(np.median(tree.query(sample, k=2, workers=num_threads())[0][:, 1]))
    floor = 2.0 * spacing
    if floor <= cfg.icp_thresholds_m[-1]:
        return cfg
    thresholds = tuple(dict.fromkeys(max(t, floor) for t in cfg.icp_thresholds_m))
    return dataclasses.replace(cfg, icp_thresholds_m=thresholds)


def fuse_scan(tls: PointCloud, uav: PointCloud, cfg: FusionConfig = FusionConfig(), *, pairs=None,
              seed: int = 0) -> FusionResult:
    """Register ``tls`` onto ``uav``, fuse them (the denser source wins per cell) and mesh the result; the
    outputs are in ``uav``'s CRS."""
    from scipy.spatial import cKDTree

    one_crs = tls.crs is not None and same_crs(tls.crs, uav.crs)
    target = check_cloud("target", uav.xyz, 10, "registration")
    tree = cKDTree(target)
    reg_cfg = spacing_aware(cfg.register, target, seed, tree)
    reg = register(tls.xyz, target, reg_cfg, pairs=pairs,
                   init=Similarity.identity() if one_crs and pairs is None else None, seed=seed, tree=tree)
    moved = dataclasses.replace(tls, xyz=reg.transform.apply(tls.xyz), crs=uav.crs)
    fused = fuse([moved, uav], cfg.fuse)
    fused.cloud.crs = uav.crs
    return FusionResult(reg, moved, fused, mesh_cloud(fused.cloud.xyz, cfg.mesh))
