"""The run of the fusion stage (``fusion``)."""

from __future__ import annotations

import dataclasses
import pathlib
import time

from gsrecon.core.config import to_dict
from gsrecon.core.crs import crs_label, write_sidecar
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.atomic import atomic_path
from gsrecon.core.io.clouds import write_cloud
from gsrecon.fusion.chain import FusionConfig, fuse_scan
from gsrecon.fusion.pairs import read_pairs
from gsrecon.pipeline.runs.inputs import cloud_input
from gsrecon.pipeline.stage import StageReport


def run_fusion(inputs: dict, out: pathlib.Path, cfg: FusionConfig) -> StageReport:
    """The scan ``inputs['tls']`` registered onto ``inputs['uav']`` (paths or clouds; ``pairs``: a homonymous
    points file), fused and meshed: ``transform.json``, ``registered.ply``, ``fused.ply``, ``mesh.EXT``,
    ``report.json``."""
    # the scan keeps its own frame (a local scanner frame is not the work CRS): registration moves it
    tls, tls_name = cloud_input({"cloud": inputs["tls"], "source": "tls"}, "registration")
    uav, uav_name = cloud_input({"cloud": inputs["uav"], "source": "uav", "crs": inputs.get("crs")}, "registration")
    pairs = read_pairs(inputs["pairs"]) if inputs.get("pairs") else None
    t0 = time.perf_counter()
    try:
        res = fuse_scan(tls, uav, cfg, pairs=pairs)
    except InputDataError as e:
        raise InputDataError(f"{tls_name} onto {uav_name}: {e}") from None
    seconds = {"fusion": round(time.perf_counter() - t0, 3)}
    reg = res.registration
    write_json(out / "transform.json", {**reg.to_json(), "source": tls_name, "target": uav_name})
    write_cloud(out / "registered.ply", dataclasses.replace(res.registered, las=None))
    write_cloud(out / "fused.ply", res.fused.cloud)
    mesh_path = out / f"mesh.{cfg.mesh_format}"
    with atomic_path(mesh_path) as tmp:
        res.mesh.to_trimesh().export(str(tmp), file_type=cfg.mesh_format)
    write_sidecar(mesh_path, uav.crs)
    summary = {"coarse": reg.coarse_method, "icp_rmse_m": reg.fine.rmse, "icp_fitness": reg.fine.fitness,
               "scale": reg.transform.scale, "translation_m": reg.transform.t.tolist(),
               "fused_points": len(res.fused.cloud), "kept_per_source": dict(zip(("tls", "uav"),
                                                                                 res.fused.kept_per_source)),
               "mesh_vertices": len(res.mesh.vertices), "mesh_triangles": len(res.mesh.triangles),
               "crs": crs_label(uav.crs)}
    write_json(out / "report.json", {**summary, "source": tls_name, "target": uav_name,
                                     "cloud_to_cloud": reg.cloud_to_cloud, "config": to_dict(cfg)})
    return StageReport(summary, seconds)

