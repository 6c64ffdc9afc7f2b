"""``gsrecon partition``: split the scene into a grid of blocks and assign images to blocks.

Sparse points are cleaned by statistical outlier removal; the xy bounding box of the rest is
cut into a uniform grid (a block count or a block size in metres); each block's core box is
grown by a margin into its expanded box. An image serves a block when the share of its 2D
keypoints whose 3D points fall in the expanded box exceeds ``image_ratio`` (the 3D-2D keypoint
mapping of the splatting paper, section 2.1); an image may serve several blocks.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.atomic import write_json
from gsrecon.sfm.colmap import load_model


@dataclasses.dataclass(frozen=True)
class PartitionConfig:
    blocks_x: int = 2
    blocks_y: int = 2
    block_size_m: float = 0.0        # > 0: blocks of this size instead of blocks_x x blocks_y
    margin_ratio: float = 0.2        # expanded box = core box grown by this share of the block size
    image_ratio: float = 0.2         # share of an image's 3D-linked keypoints inside the expanded box
    min_images: int = 3
    outlier_neighbors: int = 16
    outlier_std_ratio: float = 2.5

    def __post_init__(self):
        if self.block_size_m < 0 or self.blocks_x < 1 or self.blocks_y < 1:
            raise ConfigError("partition: blocks_x, blocks_y >= 1 and block_size_m >= 0 required")
        if not 0 < self.image_ratio <= 1:
            raise ConfigError(f"partition.image_ratio must be in (0, 1], got {self.image_ratio}")


@dataclasses.dataclass
class PartitionResult:
    blocks: list[dict]
    n_points: int
    n_outliers: int

    @property
    def usable(self) -> list[dict]:
        return [b for b in self.blocks if b["status"] == "ok"]


def grid_boxes(xmin, ymin, xmax, ymax, cfg: PartitionConfig) -> list[tuple[int, int, list[float]]]:
    if cfg.block_size_m > 0:
        nx = max(1, math.ceil((xmax - xmin) / cfg.block_size_m))
        ny = max(1, math.ceil((ymax - ymin) / cfg.block_size_m))
    else:
        nx, ny = cfg.blocks_x, cfg.blocks_y
    xs = np.linspace(xmin, xmax, nx + 1)
    ys = np.linspace(ymin, ymax, ny + 1)
    return [(i, j, [float(xs[i]), float(ys[j]), float(xs[i + 1]), float(ys[j + 1])])
            for j in range(ny) for i in range(nx)]


def partition(sfm_dir, out, cfg: PartitionConfig = PartitionConfig()) -> PartitionResult:
    import open3d as o3d

    rec, info = load_model(sfm_dir)
    ids = np.array(list(rec.points3D.keys()), dtype=np.int64)
    if len(ids) < 10:
        raise InputDataError(f"{sfm_dir}: the sparse model has {len(ids)} points; partition needs at least 10")
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    _, keep = pcd.remove_statistical_outlier(cfg.outlier_neighbors, cfg.outlier_std_ratio)
    keep = np.asarray(keep, dtype=np.int64)
    inlier = np.zeros(len(ids), dtype=bool)
    inlier[keep] = True
    pos = {int(i): k for k, i in enumerate(ids)}
    xy = xyz[inlier, :2]
    xmin, ymin = xy.min(axis=0)
    xmax, ymax = xy.max(axis=0)
    # per image: the xy of the (inlier) 3D points its keypoints observe
    obs = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        pids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        k = np.array([pos[int(p)] for p in pids if int(p) in pos], dtype=np.int64)
        k = k[inlier[k]] if len(k) else k
        obs[im.name] = xyz[k, :2]
    blocks = []
    for i, j, core in grid_boxes(xmin, ymin, xmax, ymax, cfg):
        mx = cfg.margin_ratio * (core[2] - core[0])
        my = cfg.margin_ratio * (core[3] - core[1])
        exp = [core[0] - mx, core[1] - my, core[2] + mx, core[3] + my]

        def inside(p, box):
            return (p[:, 0] >= box[0]) & (p[:, 0] <= box[2]) & (p[:, 1] >= box[1]) & (p[:, 1] <= box[3])

        images = sorted(n for n, p in obs.items() if len(p) and inside(p, exp).mean() >= cfg.image_ratio)
        in_block = inlier & inside(xyz[:, :2], exp)
        status = "ok" if len(images) >= cfg.min_images and in_block.sum() >= 10 else \
            f"too few images ({len(images)} < {cfg.min_images})" if len(images) < cfg.min_images else \
            f"too few sparse points ({int(in_block.sum())})"
        blocks.append({"id": f"block_{i}_{j}", "grid": [i, j], "core_box": core, "expanded_box": exp,
                       "images": images, "n_images": len(images), "n_points": int(in_block.sum()),
                       "point_ids": ids[in_block].tolist(), "status": status})
    out = pathlib.Path(out)
    write_json(out / "blocks.json", {"sfm": str(pathlib.Path(sfm_dir).resolve()), "frame": "sparse model frame (georeferenced: "
                                     f"{info.get('georeferenced')})", "config": dataclasses.asdict(cfg),
                                     "n_points": int(len(ids)), "n_outliers": int((~inlier).sum()),
                                     "blocks": blocks})
    return PartitionResult(blocks, int(len(ids)), int((~inlier).sum()))
