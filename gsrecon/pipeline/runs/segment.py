"""The run of the tree segmentation (``segment``)."""

from __future__ import annotations

import pathlib
import time

from gsrecon.pipeline.runs.inputs import target_crs
from gsrecon.pipeline.stage import StageReport
from gsrecon.seg.config import SegmentConfig
from gsrecon.seg.infer import segment


def run_segment(inputs: dict, out: pathlib.Path, cfg: SegmentConfig, *, mask: pathlib.Path | None = None
                ) -> StageReport:
    """The tree mask of ``inputs['ortho']`` by ``inputs['model']``: ``out/trees.tif`` unless ``mask`` names
    another file (.tif keeps the georeferencing; .png writes a JSON grid sidecar)."""
    path = mask or out / "trees.tif"
    t0 = time.perf_counter()
    info = segment(inputs["ortho"], inputs["model"], path, cfg, crs=target_crs(inputs))
    dt = time.perf_counter() - t0
    return StageReport({**info, "mask": str(path), "ortho": str(pathlib.Path(inputs["ortho"]).resolve()),
                        "mpix_per_s": info["width"] * info["height"] / dt / 1e6},
                       {"segment": round(dt, 3)})

