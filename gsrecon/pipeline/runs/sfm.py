"""The runs of the SfM (``sfm``) and the block partition (``partition``)."""

from __future__ import annotations

import pathlib

from gsrecon.core.crs import crs_label, parse_crs
from gsrecon.pipeline.runs.inputs import without
from gsrecon.pipeline.stage import StageReport, path_or_none
from gsrecon.sfm.colmap import SfmConfig, run_sfm
from gsrecon.sfm.partition import PartitionConfig, partition


def run_sfm_stage(inputs: dict, out: pathlib.Path, cfg: SfmConfig) -> StageReport:
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()                   # run_sfm writes its folder atomically
    res = run_sfm(inputs["images"], out, cfg, cameras_json=path_or_none(inputs.get("cameras")),
                  gcp_file=path_or_none(inputs.get("gcps")))
    summary = without(res.summary(), "out", "timings_s")
    summary["crs_label"] = crs_label(parse_crs(res.crs)) if res.crs else "no CRS"
    return StageReport(summary, dict(res.timings_s))


def run_partition(inputs: dict, out: pathlib.Path, cfg: PartitionConfig) -> StageReport:
    res = partition(inputs["sfm"], out, cfg)
    rows = [{"block": b["id"], "images": b["n_images"], "points": b["n_points"], "status": b["status"]}
            for b in res.blocks]
    return StageReport({"blocks": len(res.blocks), "usable": len(res.usable), "outliers": res.n_outliers},
                       table=(["block", "images", "points", "status"], rows))

