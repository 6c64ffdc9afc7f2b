"""What the runs share: a run's inputs brought into the work CRS (``--crs``), and the summary of a
result without its bulky keys."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from gsrecon.core.crs import adopt, parse_crs, require_metric, transform_points
from gsrecon.core.io.clouds import PointCloud, read_cloud
from gsrecon.core.io.rasters import Raster, read_raster, warp
from gsrecon.core.io.vectors import Footprints, describe_footprints, read_footprints
from gsrecon.pipeline.stage import path_or_none

log = logging.getLogger(__name__)


def without(d: dict, *keys: str) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def target_crs(inputs: dict):
    """``inputs['crs']`` (``--crs``): the CRS to work in, where the inputs must be brought to."""
    return parse_crs(inputs.get("crs"), "--crs") if inputs.get("crs") else None


def cloud_input(inputs: dict, purpose: str) -> tuple[PointCloud, str]:
    """The input cloud (a path, or a :class:`PointCloud` with its ``source`` name) in the work CRS (``crs``:
    assigned where it has none, reprojected where it differs) and its name for messages; refused if it is
    not metric (an SfM model nothing placed, or degrees)."""
    value = inputs["cloud"]
    cloud, source = (value, inputs.get("source", "cloud")) if isinstance(value, PointCloud) else \
        (read_cloud(value), str(value))
    target = target_crs(inputs)
    action = adopt(cloud.crs, target, source, "points")
    if action == "assign":
        cloud = dataclasses.replace(cloud, crs=target)
    elif action == "reproject":
        require_metric(cloud.crs if cloud.crs.is_geographic else None, source, "reprojection")
        cloud = dataclasses.replace(cloud, xyz=transform_points(cloud.xyz, cloud.crs, target), crs=target)
    require_metric(cloud.crs, source, purpose)
    return cloud, source


def raster_input(path, sidecar, target) -> Raster:
    """A raster input in the work CRS (assigned where it has none, warped where it differs)."""
    r = read_raster(path, sidecar=path_or_none(sidecar))
    action = adopt(r.crs, target, str(path), "raster")
    if action == "assign":
        r.crs = target
    elif action == "reproject":
        r = warp(r, target)
    return r


def footprints_input(path, id_field: str, target) -> Footprints:
    """The user's footprints in the work CRS (assigned where the file names none, reprojected where it
    differs and ``--crs`` asks for it)."""
    import shapely

    fps = read_footprints(path, id_field)
    action = adopt(fps.crs, target, str(path), "footprints")
    if action == "reproject":
        src = fps.crs
        fps.polygons = [shapely.transform(p, lambda xy: transform_points(
            np.column_stack([xy, np.zeros(len(xy))]), src, target)[:, :2]) for p in fps.polygons]
    if action != "keep":
        fps.crs = target
    log.info("%s", describe_footprints(fps))
    for fid, why in fps.repaired.items():
        log.warning("%s: footprint %s %s", path, fid, why)
    return fps

