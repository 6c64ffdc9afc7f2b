"""The runs of the splatting stages: ``fit`` and ``export``."""

from __future__ import annotations

import pathlib

from gsrecon.pipeline.stage import StageReport, path_or_none
from gsrecon.splat.config import ExportConfig, FitConfig, OrthoConfig, RayConfig
from gsrecon.splat.export import export_dense, export_ortho
from gsrecon.splat.fit import fit


def run_fit(inputs: dict, out: pathlib.Path, cfg: FitConfig, *, block_id: str | None = None, resume: bool = True,
            executor: str = "local", ray_cfg: RayConfig | None = None) -> StageReport:
    res = fit(inputs["blocks"], out, cfg, block_id=block_id, images_dir=path_or_none(inputs.get("images")),
              resume=resume, executor=executor, ray_cfg=ray_cfg)
    rows = [{"block": b.block_id, "status": b.status, "gaussians": b.n_gaussians, "train": b.n_train,
             "test": b.n_test, "test_psnr_db": b.test.get("psnr_db"), "test_ssim": b.test.get("ssim"),
             "seconds": b.seconds} for b in res.blocks]
    return StageReport({**res.summary(), "quality": cfg.quality, "scene_test": res.scene_test},
                       table=(["block", "status", "gaussians", "train", "test", "test_psnr_db", "test_ssim",
                               "seconds"], rows))


def run_export(inputs: dict, out: pathlib.Path, cfg: ExportConfig, *, dense: pathlib.Path | None = None,
               ortho_dir: pathlib.Path | None = None, gsd_m: float = 0.1, parts: tuple = ("dense", "ortho")
               ) -> StageReport:
    """The dense cloud (``out/dense.ply`` unless ``dense`` names another file) and the orthophoto + DSM
    (``out/ortho.tif``, ``dsm.tif`` unless ``ortho_dir``), of the parts asked for."""
    summary = {}
    if "dense" in parts:
        path = dense or out / "dense.ply"
        res = export_dense(inputs["fit"], path, cfg)
        summary.update(points=res.n_points, per_block=res.per_block, confirmed=res.confirmed, dense=str(path))
    if "ortho" in parts:
        info = export_ortho(inputs["fit"], ortho_dir or out, OrthoConfig(gsd_m=gsd_m))
        summary.update(ortho_coverage=info["coverage"], ortho_grid=info["grid"], ortho=str(ortho_dir or out))
    return StageReport(summary)

