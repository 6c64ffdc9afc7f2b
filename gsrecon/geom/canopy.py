"""Tree-canopy masks from airborne lidar, on an orthophoto's grid: labels for the tree U-Net.

A point is canopy when it stands ``min_height_m`` above the DTM and is vegetation: by the cloud's ASPRS
classes 3–5 where they are plausible (:func:`~gsrecon.geom.classes.canopy_class_use`), otherwise by our
ground filter and the point rule of :mod:`gsrecon.geom.vegetation` (rough, or entered by the pulse, and not
on a roof plane). A pixel takes the label of the highest point in it (what an orthophoto sees: a crown over
a roof is tree); a pixel without points takes the label of the nearest pixel with one, up to ``fill_m``
away (1.5 point spacings by default), and is unlabelled (``valid`` False) beyond. Canopy specks and holes
smaller than ``min_area_m2`` are removed and filled: the morphological closing at the orthophoto's GSD.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Literal

import numpy as np

from gsrecon.core.crs import crs_label, same_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.clouds import PointCloud, read_cloud
from gsrecon.geom import raster as R
from gsrecon.geom.classes import VEGETATION_CLASSES, canopy_class_use, check_mode
from gsrecon.geom.ground import GroundConfig, ground_filter, ground_from_classes
from gsrecon.geom.vegetation import VegetationConfig, point_vegetation, records_returns

log = logging.getLogger(__name__)
NOISE_CLASSES = (7, 18)
MARGIN_M = 20.0     # points this far outside the grid still shape its DTM


@dataclasses.dataclass(frozen=True)
class CanopyConfig:
    classes: Literal["auto", "use", "ignore"] = "auto"
    min_height_m: float = 2.5          # above the DTM
    fill_m: float | None = None        # a pixel without points takes its neighbour's label this far; None: 1.5 spacings
    min_area_m2: float = 1.0           # canopy specks and holes smaller than this are removed / filled
    vegetation: VegetationConfig = VegetationConfig()

    def __post_init__(self):
        check_mode(self.classes, "canopy.classes")


@dataclasses.dataclass
class Canopy:
    mask: np.ndarray       # [H, W] bool: tree canopy
    valid: np.ndarray      # [H, W] bool: labelled (points near enough)
    info: dict


def _top_per_pixel(grid: RasterGrid, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel with points: its flat index and the index of its highest point."""
    col, row, inside = grid.world_to_index(xyz[:, 0], xyz[:, 1])
    idx = np.flatnonzero(inside)
    key = row[idx] * grid.width + col[idx]
    order = np.lexsort((xyz[idx, 2], key))
    key, idx = key[order], idx[order]
    last = np.r_[key[1:] != key[:-1], True]
    return key[last], idx[last]


def _remove_small(mask: np.ndarray, min_px: int) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    size = np.bincount(lab.ravel(), minlength=n + 1)
    keep = size >= min_px
    keep[0] = False
    return keep[lab]


def canopy_mask(cloud: PointCloud, grid: RasterGrid, cfg: CanopyConfig = CanopyConfig()) -> Canopy:
    """The canopy of ``cloud`` on ``grid`` (same CRS)."""
    from scipy import ndimage

    xmin, ymin, xmax, ymax = grid.bounds
    xyz = cloud.xyz
    near = ((xyz[:, 0] >= xmin - MARGIN_M) & (xyz[:, 0] <= xmax + MARGIN_M)
            & (xyz[:, 1] >= ymin - MARGIN_M) & (xyz[:, 1] <= ymax + MARGIN_M))
    if near.sum() < 10:
        raise InputDataError(f"the point cloud ({len(xyz)} points) does not cover the orthophoto's area "
                             f"({xmin:.1f}, {ymin:.1f}, {xmax:.1f}, {ymax:.1f})")
    cloud = cloud.subset(near)
    xyz = cloud.xyz
    classes = cloud.fields.get("classification")
    use = canopy_class_use(classes, cfg.classes)
    if use.used:
        ground = ground_from_classes(xyz, classes, GroundConfig())
        keep = ~np.isin(classes, NOISE_CLASSES)
    else:
        ground = ground_filter(xyz, GroundConfig())
        keep = ~ground.low_noise
    dtm_z = R.sample_bilinear(ground.dtm, ground.grid, xyz[:, :2])
    above = keep & ~ground.ground & (xyz[:, 2] - dtm_z >= cfg.min_height_m)   # NaN DTM: not above
    if use.used:
        canopy = above & np.isin(classes, VEGETATION_CLASSES)
    else:
        canopy = np.zeros(len(xyz), dtype=bool)
        returns = cloud.fields.get("number_of_returns")
        canopy[above] = point_vegetation(xyz[above], cfg.vegetation,
                                         number_of_returns=None if returns is None else returns[above],
                                         recorded=records_returns(returns))
    spacing = R.point_spacing(xyz[keep])
    fill_m = cfg.fill_m if cfg.fill_m is not None else 1.5 * spacing
    label = np.full(grid.height * grid.width, -1, dtype=np.int8)
    pix, top = _top_per_pixel(grid, xyz[keep])
    label[pix] = canopy[keep][top]
    label = label.reshape(grid.height, grid.width)
    empty = label < 0
    if empty.all():
        raise InputDataError("no point of the cloud falls on the orthophoto's grid")
    dist, (ri, ci) = ndimage.distance_transform_edt(empty, return_indices=True)
    valid = dist * grid.gsd_m <= max(fill_m, grid.gsd_m)
    mask = (label[ri, ci] == 1) & valid
    min_px = max(1, int(round(cfg.min_area_m2 / grid.gsd_m ** 2)))
    mask = _remove_small(mask, min_px)
    mask |= ~mask & ~_remove_small(~mask, min_px) & valid     # holes smaller than min_px: filled
    info = {"classes": use.to_json(), "points": int(len(xyz)), "canopy_points": int(canopy.sum()),
            "spacing_m": round(spacing, 3), "fill_m": round(fill_m, 3), "min_height_m": cfg.min_height_m,
            "canopy_share": float(mask[valid].mean()) if valid.any() else 0.0,
            "valid_share": float(valid.mean())}
    return Canopy(mask, valid, info)


def canopy_labels(path, grid: RasterGrid, crs, cfg: CanopyConfig = CanopyConfig()) -> Canopy:
    """:func:`canopy_mask` of the cloud file at ``path`` on an orthophoto's ``grid`` and ``crs``: a cloud in
    another CRS is refused; one that names none is taken to be in the orthophoto's, with a warning."""
    cloud = read_cloud(path)
    if cloud.crs is not None and crs is not None and not same_crs(cloud.crs, crs):
        raise InputDataError(f"{path}: the cloud is in {crs_label(cloud.crs)}, the orthophoto in {crs_label(crs)}; "
                             f"reproject one of them")
    if cloud.crs is None and crs is not None:
        log.warning("%s names no CRS: taken to be the orthophoto's, %s", path, crs_label(crs))
    try:
        return canopy_mask(cloud, grid, cfg)
    except InputDataError as e:
        raise InputDataError(f"{path}: {e}") from None
