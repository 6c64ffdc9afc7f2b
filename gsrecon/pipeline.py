"""``gsrecon run``: the stages chained in one run folder.

Stages that are not built yet are listed as such and never faked. A stage whose
manifest matches its config and inputs is skipped (see :mod:`gsrecon.core.workspace`).
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time

from gsrecon.core.config import ConfigError, from_dict, read_yaml
from gsrecon.core.workspace import Workspace
from gsrecon.geom.buildings import BuildingsConfig
from gsrecon.geom.ground import GroundConfig
from gsrecon.sfm.colmap import SfmConfig
from gsrecon.seg.infer import SegmentConfig
from gsrecon.sfm.partition import PartitionConfig
from gsrecon.splat.export import ExportConfig
from gsrecon.splat.fit import FitConfig, quality_config
from gsrecon.synth.config import SynthConfig, preset

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class StageInfo:
    name: str
    what: str
    built: bool
    issue: str = ""
    waits: bool = False  # built, but its input comes from a stage not built yet


# the stage map of docs/architecture.md, in run order
STAGES = [
    StageInfo("synth", "synthetic UAV town + ground truth", True),
    StageInfo("check", "ground-truth validity (CityJSON schema, watertight solids, outputs present)", True),
    StageInfo("sfm", "pycolmap SfM, georeferencing", True),
    StageInfo("partition", "block partition", True),
    StageInfo("fit", "per-block Gaussian splatting (Lightning, densification, GaussianPro propagation)", True),
    StageInfo("export", "dense cloud, true orthophoto and DSM from the fitted blocks, scored against the truth",
              True),
    StageInfo("segment", "tree mask of the orthophoto (U-Net, ONNX Runtime), scored against the truth", True),
    StageInfo("ground", "ground filter of the airborne lidar (CSF + levelling + DTM re-test), scored against "
                        "its classes", True),
    StageInfo("buildings", "building solids from the airborne lidar and the tree mask (LoD2.2 over the roof "
                           "planes' partition, LoD1.2 boxes where that fails), scored against the truth", True),
    StageInfo("uav-buildings", "building solids from the exported dense cloud (the images-only chain) and the "
                               "tree mask, scored against the truth", True),
    StageInfo("fusion", "TLS + UAV registration, fusion, mesh (gsrecon register/fuse/mesh)", False,
              "#6 built as commands (register/fuse/mesh on export's dense.ply); not chained in run yet"),
    StageInfo("cfd", "CFD domain, OpenFOAM case, comfort", False, "no issue yet"),
]
STAGE_NAMES = [s.name for s in STAGES]


@dataclasses.dataclass(frozen=True)
class RunConfig:
    synth: SynthConfig = dataclasses.field(default_factory=lambda: preset("demo"))
    sfm: SfmConfig = dataclasses.field(default_factory=SfmConfig)
    partition: PartitionConfig = dataclasses.field(default_factory=PartitionConfig)
    fit: FitConfig = dataclasses.field(default_factory=lambda: quality_config("draft"))
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    segment_model: str = "models/treeseg-synth.onnx"
    ground: GroundConfig = dataclasses.field(default_factory=GroundConfig)
    buildings: BuildingsConfig = dataclasses.field(default_factory=BuildingsConfig)
    stages: tuple[str, ...] = tuple(STAGE_NAMES)


def load_run_config(path: str | pathlib.Path | None, overrides: dict | None = None) -> RunConfig:
    """A :class:`RunConfig` from YAML: ``synth: {preset: NAME, ...overrides}``, ``stages: [...]``."""
    data = read_yaml(path) if path else {}
    if overrides:
        from gsrecon.core.config import merge

        data = merge(data, overrides)
    source = str(path) if path else "defaults"
    keys = {"synth", "sfm", "partition", "fit", "export", "segment", "segment_model", "ground", "buildings", "stages"}
    unknown = set(data) - keys
    if unknown:
        raise ConfigError(f"unknown config key {sorted(unknown)[0]!r} in {source}; "
                          f"valid keys: {', '.join(sorted(keys))}")
    synth_data = dict(data.get("synth") or {})
    base = preset(synth_data.get("preset", "demo"))
    synth_data.pop("preset", None)
    synth = from_dict(SynthConfig, synth_data, source=source, prefix="synth.", base=base)
    stages = tuple(data.get("stages", STAGE_NAMES))
    for s in stages:
        if s not in STAGE_NAMES:
            raise ConfigError(f"unknown stage {s!r} in {source}; choose from {', '.join(STAGE_NAMES)}")
    sfm = from_dict(SfmConfig, dict(data.get("sfm") or {}), source=source, prefix="sfm.")
    part = from_dict(PartitionConfig, dict(data.get("partition") or {}), source=source, prefix="partition.")
    fit_data = dict(data.get("fit") or {})
    fit_base = quality_config(fit_data.pop("quality", "draft"))
    fit = from_dict(FitConfig, fit_data, source=source, prefix="fit.", base=fit_base)
    export = from_dict(ExportConfig, dict(data.get("export") or {}), source=source, prefix="export.")
    seg = from_dict(SegmentConfig, dict(data.get("segment") or {}), source=source, prefix="segment.")
    model = data.get("segment_model", RunConfig.segment_model)
    if not isinstance(model, str):
        raise ConfigError(f"'segment_model' in {source}: expected a path string, got {model!r}")
    ground = from_dict(GroundConfig, dict(data.get("ground") or {}), source=source, prefix="ground.")
    bld = from_dict(BuildingsConfig, dict(data.get("buildings") or {}), source=source, prefix="buildings.")
    return RunConfig(synth=synth, sfm=sfm, partition=part, fit=fit, export=export, segment=seg, segment_model=model, ground=ground,
                     buildings=bld, stages=stages)


def check_synth(folder: pathlib.Path) -> dict:
    """Validate a synth folder: expected files present, GT CityJSON valid, solids watertight."""
    from gsrecon.core.io.cityjson import validate_cityjson

    expected = ["cameras.json", "ortho/ortho.tif", "ortho/ortho.json", "ortho/trees.png", "ortho/dsm.tif",
                "lidar/als.las", "lidar/tls.ply", "gt/buildings.city.json", "gt/planes.json", "gt/terrain.ply",
                "gt/trees.json", "gt/surface.ply", "gt/surface_all.ply"]
    missing = [e for e in expected if not (folder / e).is_file()]
    if not list((folder / "images").glob("*.jpg")):
        missing.append("images/*.jpg")
    problems = validate_cityjson(folder / "gt/buildings.city.json") if not missing else []
    return {"missing": missing, "cityjson_problems": problems, "ok": not missing and not problems}


def _buildings_text(prefix: str, s: dict) -> str:
    return (f"{prefix}{s['valid']}/{s['models']} valid solids for {s['gt_buildings']} buildings "
            f"({s.get('lod22', 0)} LoD2.2), footprint IoU {s['footprint_iou']:.3f}, roof-plane F1 {s['plane_f1']:.2f}")


def _stage(ws: Workspace, name: str, config, inputs: dict, body) -> str:
    """Run ``body(stage_run)`` unless the stage's manifest is current."""
    if ws.is_current(name, config, inputs):
        return "up to date (skipped)"
    with ws.stage(name, config, inputs) as st:
        body(st)
    return "done"


def run(cfg: RunConfig, out: str | pathlib.Path) -> list[dict]:
    """Run the configured stages in ``out``; returns one row per stage for the report."""
    from gsrecon.core.io.atomic import write_json
    from gsrecon.synth.generate import synthesize

    ws = Workspace(out)
    rows = []

    def synth_body(st):
        res = synthesize(cfg.synth, st.folder)
        st.timings.update(res.timings_s)
        st.summary.update({k: v for k, v in res.summary().items() if k not in ("out", "timings_s")})

    def sfm_body(st):
        from gsrecon.sfm.colmap import run_sfm

        # run_sfm writes its folder atomically; the stage folder is recreated empty by ws.stage
        st.folder.rmdir()
        res = run_sfm(ws.stage_dir("synth") / "images", st.folder, cfg.sfm,
                      cameras_json=ws.stage_dir("synth") / "cameras.json")
        st.timings.update(res.timings_s)
        st.summary.update({k: v for k, v in res.summary().items() if k not in ("out", "timings_s")})

    def partition_body(st):
        from gsrecon.sfm.partition import partition

        res = partition(ws.stage_dir("sfm"), st.folder, cfg.partition)
        st.summary.update({"blocks": len(res.blocks), "usable": len(res.usable), "outliers": res.n_outliers})

    def fit_body(st):
        from gsrecon.splat.fit import fit

        res = fit(ws.stage_dir("partition") / "blocks.json", st.folder, cfg.fit)
        st.summary.update(res.summary())

    def export_body(st):
        from gsrecon.core.io.clouds import read_ply
        from gsrecon.eval.cloud import cloud_metrics
        from gsrecon.splat.export import OrthoConfig, export_dense, export_ortho

        synth = ws.stage_dir("synth")
        res = export_dense(ws.stage_dir("fit"), st.folder / "dense.ply", cfg.export)
        info = export_ortho(ws.stage_dir("fit"), st.folder, OrthoConfig(gsd_m=cfg.synth.ortho_gsd_m))
        m = cloud_metrics(read_ply(st.folder / "dense.ply").xyz, read_ply(synth / "gt" / "surface.ply").xyz,
                          (0.2, 0.5))
        write_json(st.folder / "metrics.json", {"reference": "synth/gt/surface.ply", **m.to_json(),
                                                "ortho_coverage": info["coverage"]})
        st.summary.update({"points": res.n_points, "accuracy_m": m.accuracy_mean_m,
                           "completeness_m": m.completeness_mean_m, "fscore_0.5": m.fscore[0.5],
                           "fscore_0.2": m.fscore[0.2], "ortho_coverage": info["coverage"]})

    def segment_ortho() -> tuple[pathlib.Path, bool]:
        """The orthophoto the tree mask comes from: the one rendered from the fitted scene when
        this run exports one (the images-only chain), else the town's true orthophoto."""
        if "export" in cfg.stages:
            return ws.stage_dir("export") / "ortho.tif", True
        return ws.stage_dir("synth") / "ortho" / "ortho.tif", False

    def segment_body(st):
        import numpy as np

        from gsrecon.core.io.rasters import read_geotiff, read_raster
        from gsrecon.eval.masks import mask_metrics_on_grid
        from gsrecon.seg.infer import segment

        ortho, rendered = segment_ortho()
        info = segment(ortho, cfg.segment_model, st.folder / "trees.tif", cfg.segment)
        pred, grid = read_geotiff(st.folder / "trees.tif")
        synth = ws.stage_dir("synth")
        gt, gt_grid = read_raster(synth / "ortho" / "trees.png", sidecar=synth / "ortho" / "ortho.json")
        gt = gt[..., 0] if gt.ndim == 3 else gt
        # a rendered orthophoto is scored where the fitted scene covers it (its DSM is finite there)
        valid = np.isfinite(read_geotiff(ortho.parent / "dsm.tif")[0]) if rendered else None
        m = mask_metrics_on_grid(pred, grid, gt, gt_grid, valid)
        write_json(st.folder / "metrics.json", {"ortho": str(ortho), "rendered": rendered,
                                                "model": cfg.segment_model, **m})
        st.summary.update({"dice": m["dice"], "accuracy": m["accuracy"], "runtime": info["runtime"],
                           "rendered_ortho": rendered, "scored_share": m["scored_share"]})

    def ground_body(st):
        from gsrecon.core.io.clouds import read_las
        from gsrecon.geom.ground import filter_errors, ground_filter, write_ground

        als = read_las(ws.stage_dir("synth") / "lidar" / "als.las")
        res = ground_filter(als.xyz, cfg.ground)
        write_ground(st.folder, als, res, source="synth/lidar/als.las", config=cfg.ground)
        e = filter_errors(res.ground, als.fields["classification"] == 2)
        write_json(st.folder / "metrics.json", e)
        st.summary.update({"total_error": e["total"], "type1": e["type1"], "type2": e["type2"],
                           "kappa": e["kappa"]})

    def buildings_from(st, cloud, source: str, mask, grid):
        """Building solids from ``cloud`` (a PointCloud) and a tree mask, scored against the town."""
        from gsrecon.eval.buildings import evaluate_buildings
        from gsrecon.geom.buildings import reconstruct, write_buildings

        res = reconstruct(cloud.xyz, cfg.buildings, rgb=cloud.fields.get("rgb"), tree_mask=mask, mask_grid=grid)
        rep = write_buildings(st.folder, res, source=source, config=cfg.buildings)
        m = evaluate_buildings(st.folder, ws.stage_dir("synth"))
        write_json(st.folder / "metrics.json", m)
        st.summary.update({"models": rep["models"], "valid": rep["valid"], "candidates": rep["buildings"],
                           "lod22": sum(1 for r in res.models if r.solid.lod == "2.2"),
                           "gt_buildings": len(m["buildings"]), "footprint_iou": m["mean_footprint_iou"],
                           "plane_f1": m["planes"]["f1"]})

    def buildings_body(st):
        from gsrecon.core.io.clouds import read_las
        from gsrecon.core.io.rasters import read_raster

        synth = ws.stage_dir("synth")
        mask, grid = read_raster(synth / "ortho" / "trees.png", sidecar=synth / "ortho" / "ortho.json")
        buildings_from(st, read_las(synth / "lidar" / "als.las"), "synth/lidar/als.las", mask, grid)

    def uav_buildings_body(st):
        from gsrecon.core.io.clouds import read_ply
        from gsrecon.core.io.rasters import read_geotiff

        mask, grid = read_geotiff(ws.stage_dir("segment") / "trees.tif")
        buildings_from(st, read_ply(ws.stage_dir("export") / "dense.ply"), "export/dense.ply", mask, grid)

    def check_body(st):
        result = check_synth(ws.stage_dir("synth"))
        st.summary.update(result)
        write_json(st.folder / "check.json", result)

    for info in STAGES:
        if info.name not in cfg.stages:
            continue
        row = {"stage": info.name, "what": info.what, "seconds": None}
        rows.append(row)
        if not info.built:
            row["status"] = f"waiting ({info.issue})" if info.waits else f"not built yet ({info.issue})"
            continue
        t0 = time.perf_counter()
        if info.name == "synth":
            row["status"] = _stage(ws, "synth", cfg.synth, {}, synth_body)
        elif info.name == "check":
            gt = ws.stage_dir("synth") / "gt" / "buildings.city.json"
            if not gt.exists():
                row["status"] = "failed: no synth output"
                continue
            row["status"] = _stage(ws, "check", {"synth": str(ws.stage_dir("synth"))}, {"buildings": gt}, check_body)
            m = ws.manifest("check") or {}
            if not m.get("summary", {}).get("ok", False):
                s = m.get("summary", {})
                row["status"] = f"FAILED: {(s.get('missing', []) + s.get('cityjson_problems', []))[:3]}"
        elif info.name == "sfm":
            images = ws.stage_dir("synth") / "images"
            if not images.is_dir():
                row["status"] = "failed: no synth images"
                continue
            inputs = {"images": images, "cameras": ws.stage_dir("synth") / "cameras.json"}
            if (ws.stage_dir("synth") / "gcp_list.txt").is_file():
                inputs["gcps"] = ws.stage_dir("synth") / "gcp_list.txt"
            row["status"] = _stage(ws, "sfm", cfg.sfm, inputs, sfm_body)
            s = (ws.manifest("sfm") or {}).get("summary", {})
            row["what"] += f": {s.get('n_registered')}/{s.get('n_images')} images, {s.get('n_points')} points"
        elif info.name == "partition":
            sparse = ws.stage_dir("sfm") / "sfm.json"
            if not sparse.exists():
                row["status"] = "failed: no sfm output"
                continue
            row["status"] = _stage(ws, "partition", cfg.partition, {"sfm": sparse}, partition_body)
            s = (ws.manifest("partition") or {}).get("summary", {})
            row["what"] += f": {s.get('usable')}/{s.get('blocks')} blocks usable"
        elif info.name == "fit":
            blocks = ws.stage_dir("partition") / "blocks.json"
            if not blocks.exists():
                row["status"] = "failed: no partition output"
                continue
            row["status"] = _stage(ws, "fit", cfg.fit, {"blocks": blocks}, fit_body)
            s = (ws.manifest("fit") or {}).get("summary", {})
            if "fitted" in s:
                psnr = s.get("test_psnr_db")
                row["what"] += (f": {s['fitted']}/{s['blocks']} blocks, {s['gaussians']} Gaussians, held-out PSNR "
                                + (f"{psnr:.1f} dB" if psnr is not None else "n/a") + f" ({cfg.fit.quality})")
        elif info.name == "export":
            fitj = ws.stage_dir("fit") / "fit.json"
            if not fitj.exists():
                row["status"] = "failed: no fit output"
                continue
            row["status"] = _stage(ws, "export", cfg.export, {"fit": fitj}, export_body)
            s = (ws.manifest("export") or {}).get("summary", {})
            if "points" in s:
                row["what"] = (f"dense cloud {s['points']} points: accuracy {s['accuracy_m']:.3f} m, completeness "
                               f"{s['completeness_m']:.3f} m, F(0.5 m) {s['fscore_0.5']:.3f}, F(0.2 m) "
                               f"{s['fscore_0.2']:.3f}; orthophoto + DSM {s['ortho_coverage']:.0%} covered")
        elif info.name == "segment":
            ortho, rendered = segment_ortho()
            model = pathlib.Path(cfg.segment_model)
            if not ortho.exists() or not model.exists():
                row["status"] = f"failed: {'no orthophoto' if not ortho.exists() else f'model {model} not found'}"
                continue
            row["status"] = _stage(ws, "segment", {"config": cfg.segment, "model": cfg.segment_model},
                                   {"ortho": ortho, "model": model}, segment_body)
            s = (ws.manifest("segment") or {}).get("summary", {})
            if "dice" in s:
                row["what"] += (f" ({'rendered from the fitted scene' if s.get('rendered_ortho') else 'true orthophoto'})"
                                f": Dice {s['dice']:.3f}, accuracy {s['accuracy']:.4f} against the true mask")
        elif info.name == "ground":
            als = ws.stage_dir("synth") / "lidar" / "als.las"
            if not als.exists():
                row["status"] = "failed: no synth lidar"
                continue
            row["status"] = _stage(ws, "ground", cfg.ground, {"als": als}, ground_body)
            s = (ws.manifest("ground") or {}).get("summary", {})
            if "total_error" in s:
                row["what"] = (f"ground filter of the airborne lidar: total error {100 * s['total_error']:.2f} % "
                               f"(type I {100 * s['type1']:.2f} %, type II {100 * s['type2']:.2f} %) against its classes")
        elif info.name == "buildings":
            synth = ws.stage_dir("synth")
            inputs = {"als": synth / "lidar" / "als.las", "trees": synth / "ortho" / "trees.png"}
            if not all(p.exists() for p in inputs.values()):
                row["status"] = "failed: no synth lidar or tree mask"
                continue
            row["status"] = _stage(ws, "buildings", cfg.buildings, inputs, buildings_body)
            s = (ws.manifest("buildings") or {}).get("summary", {})
            if "models" in s:
                row["what"] = _buildings_text(f"{cfg.buildings.method}: ", s)
        elif info.name == "uav-buildings":
            inputs = {"dense": ws.stage_dir("export") / "dense.ply", "trees": ws.stage_dir("segment") / "trees.tif"}
            if not all(p.exists() for p in inputs.values()):
                row["status"] = "failed: no dense cloud (export) or tree mask (segment)"
                continue
            row["status"] = _stage(ws, "uav-buildings", cfg.buildings, inputs, uav_buildings_body)
            s = (ws.manifest("uav-buildings") or {}).get("summary", {})
            if "models" in s:
                row["what"] = _buildings_text("from the images-only dense cloud: ", s)
        row["seconds"] = round(time.perf_counter() - t0, 1)
        row["folder"] = str(ws.stage_dir(info.name))
    return rows
