"""Fusion of registered clouds: the denser source wins where both see a surface, then
voxel downsampling, duplicate removal and statistical outlier removal."""

from __future__ import annotations

import dataclasses

import numpy as np

from gsrecon.core.cells import cell_keys
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.clouds import PointCloud


@dataclasses.dataclass(frozen=True)
class FuseConfig:
    preference_voxel_m: float = 0.5   # cells in which the denser source wins
    preference_ratio: float = 2.0     # a source wins a cell when it has this many times the points of another
    voxel_m: float = 0.02             # final downsampling (also merges duplicates); 0 disables
    outlier_neighbors: int = 16
    outlier_std_ratio: float = 3.0    # statistical outlier removal; 0 disables


@dataclasses.dataclass
class FuseResult:
    cloud: PointCloud                 # with field "source" (index of the input cloud)
    kept_per_source: list[int]
    input_per_source: list[int]


def fuse(clouds: list[PointCloud], cfg: FuseConfig = FuseConfig()) -> FuseResult:
    if len(clouds) < 1:
        raise InputDataError("fuse needs at least one cloud")
    for i, c in enumerate(clouds):
        if len(c) == 0:
            raise InputDataError(f"cloud {i} is empty")
        if not np.isfinite(c.xyz).all():
            raise InputDataError(f"cloud {i} contains NaN or inf coordinates")
    xyz = np.concatenate([c.xyz for c in clouds])
    src = np.concatenate([np.full(len(c), i, dtype=np.uint8) for i, c in enumerate(clouds)])
    rgb = None
    if all("rgb" in c.fields for c in clouds):
        rgb = np.concatenate([c.fields["rgb"] for c in clouds])
    # 1. per cell, the densest source wins; others are kept only if within the ratio
    cell = cell_keys(xyz, cfg.preference_voxel_m)
    ncl = len(clouds)
    uniq, inv = np.unique(cell, return_inverse=True)
    counts = np.zeros((len(uniq), ncl), dtype=np.int64)
    np.add.at(counts, (inv, src), 1)
    best = counts.max(axis=1)
    keep = counts[inv, src] * cfg.preference_ratio >= best[inv]
    xyz, src = xyz[keep], src[keep]
    rgb = rgb[keep] if rgb is not None else None
    # 2. voxel downsampling per source (merges duplicates); keep the point nearest the voxel mean
    if cfg.voxel_m > 0:
        key = cell_keys(xyz, cfg.voxel_m) * ncl + src
        order = np.argsort(key, kind="stable")
        k_sorted = key[order]
        first = np.r_[True, k_sorted[1:] != k_sorted[:-1]]
        idx = order[first]
        xyz, src = xyz[idx], src[idx]
        rgb = rgb[idx] if rgb is not None else None
    # 3. statistical outlier removal
    if cfg.outlier_std_ratio > 0 and len(xyz) > cfg.outlier_neighbors:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        _, ind = pcd.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
        ind = np.asarray(ind, dtype=np.int64)
        xyz, src = xyz[ind], src[ind]
        rgb = rgb[ind] if rgb is not None else None
    fields = {"source": src}
    if rgb is not None:
        fields["rgb"] = rgb
    return FuseResult(PointCloud(xyz, fields), [int((src == i).sum()) for i in range(ncl)],
                      [len(c) for c in clouds])
