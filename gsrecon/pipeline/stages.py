"""The stage table: every stage of the package as one :class:`~gsrecon.pipeline.stage.Stage` entry, with the
``run`` that ``gsrecon STAGE`` and ``gsrecon run`` both call. A ``run`` reads its inputs, calls the stage's
library function, writes its files in its folder and returns a :class:`~gsrecon.pipeline.stage.StageReport`;
scoring against a truth is the pipeline's (:mod:`gsrecon.pipeline.scores`), not the stage's. The cfd, viewer and
report stages' runs are in :mod:`gsrecon.pipeline.stages_results`."""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time

import numpy as np

from gsrecon.cfd.case import CfdConfig
from gsrecon.core.config import to_dict
from gsrecon.core.crs import adopt, common_crs, crs_label, parse_crs, require_metric, transform_points, write_sidecar
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.atomic import atomic_path
from gsrecon.core.io.clouds import PointCloud, read_cloud, write_cloud
from gsrecon.core.io.rasters import Raster, geotiff_info, read_raster, warp, write_geotiff
from gsrecon.core.io.vectors import Footprints, describe_footprints, read_footprints
from gsrecon.fusion.chain import FusionConfig, fuse_scan
from gsrecon.fusion.pairs import read_pairs
from gsrecon.geom.buildings import BuildingsConfig, reconstruct
from gsrecon.geom.buildings_io import write_buildings
from gsrecon.geom.canopy import CanopyConfig, canopy_labels
from gsrecon.geom.classes import ground_class_use
from gsrecon.geom.ground import (GroundConfig, GroundResult, ground_filter, ground_from_classes, read_ground,
                                 write_ground)
from gsrecon.pipeline.stage import Stage, StageReport, path_or_none
from gsrecon.pipeline.stages_results import cfd_line, report_line, viewer_line, run_cfd, run_report, run_viewer
from gsrecon.report import ReportConfig
from gsrecon.seg.infer import SegmentConfig, segment
from gsrecon.sfm.colmap import SfmConfig, run_sfm
from gsrecon.sfm.partition import PartitionConfig, partition
from gsrecon.splat.config import FitConfig, quality_config
from gsrecon.splat.executors import RayConfig
from gsrecon.splat.export import ExportConfig, OrthoConfig, export_dense, export_ortho
from gsrecon.splat.fit import fit
from gsrecon.synth import SynthConfig, preset, synthesize
from gsrecon.synth.check import check_synth
from gsrecon.viewer import ViewerConfig

log = logging.getLogger(__name__)


def _without(d: dict, *keys: str) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


# ---------------------------------------------------------------- synth, check

def run_synth(inputs: dict, out: pathlib.Path, cfg: SynthConfig) -> StageReport:
    res = synthesize(cfg, out)
    return StageReport({"preset": cfg.preset, "seed": cfg.seed, **_without(res.summary(), "out", "timings_s")},
                       dict(res.timings_s))


def _synth_line(r: StageReport) -> str:
    s = r.summary
    return (f"synthetic town ({s['preset']}, seed {s['seed']}): {s['n_images']} images, {s['n_buildings']} buildings, "
            f"{s['n_trees']} trees, {s['n_als_points']} ALS points, {s['n_tls_points']} TLS points")


def run_check(inputs: dict, out: pathlib.Path, cfg=None) -> StageReport:
    result = check_synth(pathlib.Path(inputs["synth"]))
    write_json(out / "check.json", result)
    problems = result["missing"] + result["cityjson_problems"]
    return StageReport(result, failed=f"{problems[:3]}" if not result["ok"] else "")


# ---------------------------------------------------------------- images

def run_sfm_stage(inputs: dict, out: pathlib.Path, cfg: SfmConfig) -> StageReport:
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()                   # run_sfm writes its folder atomically
    res = run_sfm(inputs["images"], out, cfg, cameras_json=path_or_none(inputs.get("cameras")),
                  gcp_file=path_or_none(inputs.get("gcps")))
    summary = _without(res.summary(), "out", "timings_s")
    summary["crs_label"] = crs_label(parse_crs(res.crs)) if res.crs else "no CRS"
    return StageReport(summary, dict(res.timings_s))


def _sfm_line(r: StageReport) -> str:
    s = r.summary
    geo = ""
    if s["georef_method"] == "gcp":
        check = f", left-out check RMSE {s['gcp_check_rmse_m']:.3f} m" if s["gcp_check_rmse_m"] is not None else ""
        geo = f", georeferenced by control points (residual RMSE {s['georef_rmse_m']:.3f} m{check})"
    elif s["georef_method"] == "camera_centres":
        src = {"exif_gps": "the photos' GPS", "cameras.json": "cameras.json"}.get(s["centres_from"], "known centres")
        geo = f", georeferenced by camera centres from {src} (residual RMSE {s['georef_rmse_m']:.3f} m)"
    elif s["georef_method"] == "known_poses":
        geo = ", placed by the known poses"
    else:
        geo = ", NOT GEOREFERENCED (arbitrary scale; metric stages will refuse it)"
    crs = f" in {s['crs_label']}" if s["georef_method"] else ""
    skipped = f"; {len(s['skipped_images'])} unreadable image(s) left out" if s["skipped_images"] else ""
    other = f"; other (smaller) models not kept: {s['other_models']} registered images" if s["other_models"] else ""
    return f"registered {s['n_registered']}/{s['n_images']} images, {s['n_points']} points{geo}{crs}{skipped}{other}"


def run_partition(inputs: dict, out: pathlib.Path, cfg: PartitionConfig) -> StageReport:
    res = partition(inputs["sfm"], out, cfg)
    rows = [{"block": b["id"], "images": b["n_images"], "points": b["n_points"], "status": b["status"]}
            for b in res.blocks]
    return StageReport({"blocks": len(res.blocks), "usable": len(res.usable), "outliers": res.n_outliers},
                       table=(["block", "images", "points", "status"], rows))


def _partition_line(r: StageReport) -> str:
    s = r.summary
    return f"{s['usable']} of {s['blocks']} blocks usable; {s['outliers']} outlier points removed"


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


def _fit_line(r: StageReport) -> str:
    s = r.summary
    psnr = s.get("test_psnr_db")
    held = f"held-out PSNR {psnr:.1f} dB" if psnr is not None else "no held-out views"
    return f"{s['fitted']}/{s['blocks']} blocks, {s['gaussians']} Gaussians, {held} ({s['quality']})"


def run_export(inputs: dict, out: pathlib.Path, cfg: ExportConfig, *, dense: pathlib.Path | None = None,
               ortho_dir: pathlib.Path | None = None, gsd_m: float = 0.1, parts: tuple = ("dense", "ortho")
               ) -> StageReport:
    """The dense cloud (``out/dense.ply`` unless ``dense`` names another file) and the orthophoto + DSM
    (``out/ortho.tif``, ``dsm.tif`` unless ``ortho_dir``), of the parts asked for."""
    summary = {}
    if "dense" in parts:
        path = dense or out / "dense.ply"
        res = export_dense(inputs["fit"], path, cfg)
        summary.update(points=res.n_points, per_block=res.per_block, dense=str(path))
    if "ortho" in parts:
        info = export_ortho(inputs["fit"], ortho_dir or out, OrthoConfig(gsd_m=gsd_m))
        summary.update(ortho_coverage=info["coverage"], ortho_grid=info["grid"], ortho=str(ortho_dir or out))
    return StageReport(summary)


def _export_line(r: StageReport) -> str:
    s, parts = r.summary, []
    if "points" in s:
        parts.append(f"dense cloud {s['points']} points ({', '.join(f'{k}: {v}' for k, v in s['per_block'].items())})")
    if "ortho_grid" in s:
        g = s["ortho_grid"]
        parts.append(f"orthophoto + DSM {g['width']}x{g['height']} px at {g['gsd_m']} m, "
                     f"{s['ortho_coverage']:.0%} covered")
    return "; ".join(parts)


def run_segment(inputs: dict, out: pathlib.Path, cfg: SegmentConfig, *, mask: pathlib.Path | None = None
                ) -> StageReport:
    """The tree mask of ``inputs['ortho']`` by ``inputs['model']``: ``out/trees.tif`` unless ``mask`` names
    another file (.tif keeps the georeferencing; .png writes a JSON grid sidecar)."""
    path = mask or out / "trees.tif"
    t0 = time.perf_counter()
    info = segment(inputs["ortho"], inputs["model"], path, cfg, crs=_target_crs(inputs))
    dt = time.perf_counter() - t0
    return StageReport({**info, "mask": str(path), "ortho": str(pathlib.Path(inputs["ortho"]).resolve()),
                        "mpix_per_s": info["width"] * info["height"] / dt / 1e6},
                       {"segment": round(dt, 3)})


def _segment_line(r: StageReport) -> str:
    s = r.summary
    return (f"segmented {s['width']}x{s['height']} px with {s['runtime']} ({s['mpix_per_s']:.2f} MPix/s); "
            f"tree share {s['tree_fraction']:.1%}")


def run_canopy(inputs: dict, out: pathlib.Path, cfg: CanopyConfig) -> StageReport:
    """Tree-canopy labels of ``inputs['cloud']`` on the grid and CRS of the orthophoto ``inputs['ortho']``:
    ``canopy.tif`` (1 canopy, 0 not, 255 unlabelled) and ``report.json``; a training label for the tree U-Net."""
    info = geotiff_info(inputs["ortho"])
    if info.crs is None:
        raise InputDataError(f"{inputs['ortho']}: the orthophoto names no CRS; the cloud cannot be placed on it")
    t0 = time.perf_counter()
    c = canopy_labels(inputs["cloud"], info.grid, info.crs, cfg)
    label = np.where(c.valid, c.mask.astype(np.uint8), 255).astype(np.uint8)
    write_geotiff(out / "canopy.tif", label, info.grid, crs=info.crs, nodata=255)
    dt = time.perf_counter() - t0
    summary = {**c.info, "grid": info.grid.to_json(), "crs": crs_label(info.crs)}
    write_json(out / "report.json", summary)
    return StageReport(summary, {"canopy": round(dt, 3)})


def _canopy_line(r: StageReport) -> str:
    s = r.summary
    how = "the cloud's classes" if s["classes"]["used"] else f"the point rule ({s['classes']['reason']})"
    return (f"canopy {s['canopy_share']:.1%} of the {s['valid_share']:.0%} of the orthophoto labelled, by {how}; "
            f"point spacing {s['spacing_m']} m")


# ---------------------------------------------------------------- clouds

def run_ground(inputs: dict, out: pathlib.Path, cfg: GroundConfig) -> StageReport:
    """``ground.las``, ``dtm.tif``, ``dsm.tif`` and the report of ``inputs['cloud']`` (a path or a :class:`PointCloud`);
    the :class:`GroundResult` travels on in memory to the buildings of the same run."""
    cloud, source = _cloud(inputs, "ground filtering")
    try:
        use = ground_class_use(cloud.fields.get("classification"), cfg.classes)
        res = ground_from_classes(cloud.xyz, cloud.fields["classification"], cfg) if use.used else \
            ground_filter(cloud.xyz, cfg)
    except InputDataError as e:
        raise InputDataError(f"{source}: {e}") from None
    rep = write_ground(out, cloud, res, source=source, config=cfg)
    summary = {**_without(rep, "config", "outputs"), "classes_used": use.used, "classes": use.reason}
    return StageReport(summary, {k: round(v, 3) for k, v in res.seconds.items()}, result=res)


def _ground_line(r: StageReport) -> str:
    s, p = r.summary, r.summary["parameters"]
    head = f"ground {s['ground']} / {s['points']} points ({100 * s['ground_share']:.1f} %), low noise {s['low_noise']}"
    if s.get("classes_used"):
        return f"{head}; the cloud's own classes ({s['classes']})"
    return (f"{head}; spacing {p['spacing_m']:.2f} m -> cloth {p['cloth_resolution_m']:.2f} m, "
            f"rigidness {p['rigidness']}")


def _target_crs(inputs: dict):
    """``inputs['crs']`` (``--crs``): the CRS to work in, where the inputs must be brought to."""
    return parse_crs(inputs.get("crs"), "--crs") if inputs.get("crs") else None


def _cloud(inputs: dict, purpose: str) -> tuple[PointCloud, str]:
    """The input cloud (a path, or a :class:`PointCloud` with its ``source`` name) in the work CRS (``crs``:
    assigned where it has none, reprojected where it differs) and its name for messages; refused if it is
    not metric (an SfM model nothing placed, or degrees)."""
    value = inputs["cloud"]
    cloud, source = (value, inputs.get("source", "cloud")) if isinstance(value, PointCloud) else \
        (read_cloud(value), str(value))
    target = _target_crs(inputs)
    action = adopt(cloud.crs, target, source, "points")
    if action == "assign":
        cloud = dataclasses.replace(cloud, crs=target)
    elif action == "reproject":
        require_metric(cloud.crs if cloud.crs.is_geographic else None, source, "reprojection")
        cloud = dataclasses.replace(cloud, xyz=transform_points(cloud.xyz, cloud.crs, target), crs=target)
    require_metric(cloud.crs, source, purpose)
    return cloud, source


def _raster(path, sidecar, target) -> Raster:
    """A raster input in the work CRS (assigned where it has none, warped where it differs)."""
    r = read_raster(path, sidecar=path_or_none(sidecar))
    action = adopt(r.crs, target, str(path), "raster")
    if action == "assign":
        r.crs = target
    elif action == "reproject":
        r = warp(r, target)
    return r


def _footprints(path, id_field: str, target) -> Footprints:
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


def ground_of(value, cloud: PointCloud, source: str, out: pathlib.Path, cfg: GroundConfig | None = None
              ) -> GroundResult:
    """The ground result the buildings stage stands on: one from this run (in memory), a ground folder, or
    (None) the ground stage (with ``cfg``) run now on the same cloud into ``out/ground``, saying so."""
    if isinstance(value, GroundResult):
        return value
    if value is not None:
        return read_ground(value, len(cloud))
    log.warning("no ground result given: running the ground stage first, into %s", out / "ground")
    return run_ground({"cloud": cloud, "source": source}, out / "ground", cfg or GroundConfig()).result


def run_buildings(inputs: dict, out: pathlib.Path, cfg: BuildingsConfig, *, ground_cfg: GroundConfig | None = None
                  ) -> StageReport:
    """Solids of ``inputs['cloud']`` on its ground result (``ground``: a ground folder or this run's result;
    without one the ground stage runs first, with ``ground_cfg``), with the optional tree mask (``tree_mask``,
    ``tree_mask_grid`` for a PNG's JSON grid) and orthophoto (``ortho``, ``ortho_grid``)."""
    cloud, source = _cloud(inputs, "building reconstruction")
    mask = grid = ortho = ortho_grid = None
    crss = {source: cloud.crs}
    target = _target_crs(inputs)
    if inputs.get("tree_mask"):
        mask_r = _raster(inputs["tree_mask"], inputs.get("tree_mask_grid"), target)
        mask, grid, crss[str(inputs["tree_mask"])] = mask_r.array, mask_r.grid, mask_r.crs
    if inputs.get("ortho"):
        ortho_r = _raster(inputs["ortho"], inputs.get("ortho_grid"), target)
        ortho, ortho_grid, crss[str(inputs["ortho"])] = ortho_r.array, ortho_r.grid, ortho_r.crs
        if ortho.ndim not in (2, 3):
            raise InputDataError(f"{inputs['ortho']}: an orthophoto must be a grey or colour image, "
                                 f"got shape {ortho.shape}")
    footprints = None
    if inputs.get("footprints"):
        footprints = _footprints(inputs["footprints"], inputs.get("footprint_id") or "id", target)
        crss[str(inputs["footprints"])] = footprints.crs
    crs = common_crs(crss)
    ground = ground_of(inputs.get("ground"), cloud, source, out, ground_cfg)
    try:
        res = reconstruct(cloud.xyz, ground, cfg, rgb=cloud.fields.get("rgb"), tree_mask=mask, mask_grid=grid,
                          ortho=ortho, ortho_grid=ortho_grid, classes=cloud.fields.get("classification"),
                          number_of_returns=cloud.fields.get("number_of_returns"), footprints=footprints)
    except InputDataError as e:
        raise InputDataError(f"{source}: {e}") from None
    rep = write_buildings(out, res, source=source, config=cfg, ortho=ortho, ortho_grid=ortho_grid, crs=crs)
    rows = [r.to_json() for r in res.records]
    summary = {"method": cfg.method, "models": rep["models"], "valid": rep["valid"], "candidates": rep["buildings"],
               "lod22": sum(1 for r in res.models if r.solid.lod == "2.2"),
               "ok": sum(r.status == "ok" for r in res.models),
               "fallback": sum(r.status.startswith("fallback") for r in res.models),
               "poor_fit": sum(r.status.startswith("poor fit") for r in res.models),
               "classes_used": res.classes.get("used"), "classes": res.classes.get("reason")}
    return StageReport(summary, {k: round(v, 3) for k, v in res.seconds.items()},
                       table=(["id", "status", "n_points", "height_m", "rmse_m", "coverage", "footprint_area_m2",
                               "valid"], rows), failed="" if rep["valid"] == rep["models"] else "invalid solids")


def _buildings_line(r: StageReport) -> str:
    s = r.summary
    return (f"{s['method']}: {s['models']} models ({s['valid']} valid solids, {s['lod22']} LoD2.2; {s['ok']} ok, "
            f"{s['fallback']} fallback, {s['poor_fit']} poor fit) of {s['candidates']} candidates; classes: "
            f"{'used' if s['classes_used'] else 'not used'} ({s['classes']})")


# ---------------------------------------------------------------- fusion

def run_fusion(inputs: dict, out: pathlib.Path, cfg: FusionConfig) -> StageReport:
    """The scan ``inputs['tls']`` registered onto ``inputs['uav']`` (paths or clouds; ``pairs``: a homonymous
    points file), fused and meshed: ``transform.json``, ``registered.ply``, ``fused.ply``, ``mesh.EXT``,
    ``report.json``."""
    # the scan keeps its own frame (a local scanner frame is not the work CRS): registration moves it
    tls, tls_name = _cloud({"cloud": inputs["tls"], "source": "tls"}, "registration")
    uav, uav_name = _cloud({"cloud": inputs["uav"], "source": "uav", "crs": inputs.get("crs")}, "registration")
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


def _fusion_line(r: StageReport) -> str:
    s = r.summary
    return (f"scan registered ({s['coarse']} + ICP: RMSE {s['icp_rmse_m']:.3f} m, fitness {s['icp_fitness']:.2f}), "
            f"fused {s['fused_points']} points (scan {s['kept_per_source']['tls']}, UAV {s['kept_per_source']['uav']}), "
            f"mesh {s['mesh_triangles']} triangles")


STAGES: dict[str, Stage] = {s.name: s for s in [
    Stage("synth", "synthetic UAV town + ground truth", SynthConfig, (), ("images/", "cameras.json", "ortho/",
          "lidar/", "gt/"), run_synth, _synth_line, preset=("preset", preset)),
    Stage("check", "ground-truth validity (CityJSON schema, watertight solids, outputs present)", None, ("synth",),
          ("check.json",), run_check, lambda r: "ok" if r.summary["ok"] else "FAILED"),
    Stage("sfm", "pycolmap SfM, georeferencing", SfmConfig, ("images", "cameras?", "gcps?"),
          ("sfm.json", "sparse/"), run_sfm_stage, _sfm_line),
    Stage("partition", "block partition", PartitionConfig, ("sfm",), ("blocks.json",), run_partition,
          _partition_line),
    Stage("fit", "per-block Gaussian splatting (Lightning, densification, GaussianPro propagation)", FitConfig,
          ("blocks", "images?"), ("fit.json", "BLOCK/gaussians.ply"), run_fit, _fit_line,
          preset=("quality", quality_config), resumable=True),
    Stage("export", "dense cloud, true orthophoto and DSM from the fitted blocks", ExportConfig, ("fit",),
          ("dense.ply", "ortho.tif", "dsm.tif", "ortho.json"), run_export, _export_line),
    Stage("segment", "tree mask of an orthophoto (U-Net, ONNX Runtime)", SegmentConfig, ("ortho", "model", "crs?"),
          ("trees.tif",), run_segment, _segment_line),
    Stage("canopy", "tree-canopy labels from classified lidar on an orthophoto's grid (U-Net training labels)",
          CanopyConfig, ("cloud", "ortho"), ("canopy.tif", "report.json"), run_canopy, _canopy_line),
    Stage("ground", "ground filter (CSF + levelling + DTM re-test) and DTM", GroundConfig, ("cloud", "crs?"),
          ("ground.las", "dtm.tif", "dsm.tif", "report.json", "report.md"), run_ground, _ground_line),
    Stage("buildings", "building solids on the ground result (LoD2.2 over the roof planes' partition, LoD1.2 "
                       "boxes where that fails; LoD1.3 stepped blocks)", BuildingsConfig,
          ("cloud", "ground?", "tree_mask?", "tree_mask_grid?", "ortho?", "ortho_grid?", "crs?", "footprints?",
           "footprint_id?"),
          ("buildings.city.json", "buildings.obj", "buildings.stl", "footprints.geojson", "planes.json",
           "report.json"), run_buildings, _buildings_line),
    Stage("fusion", "terrestrial scan registered onto the UAV cloud (pairs, one CRS, or features + ICP), fused, "
                    "meshed", FusionConfig, ("tls", "uav", "pairs?", "crs?"),
          ("transform.json", "registered.ply", "fused.ply", "mesh.EXT", "report.json"), run_fusion, _fusion_line),
    Stage("cfd", "urban wind: OpenFOAM cases per wind direction (best-practice domain on the DTM's terrain, "
                 "k-omega SST or k-epsilon with canopy sources), meshed, checked, solved; speed ratios at "
                 "pedestrian level, kriged", CfdConfig, ("buildings", "dtm?", "trees?", "tree_mask?", "dsm?", "wind?", "ortho?"),
          ("cfd.json",), run_cfd, cfd_line, issue="#24", resumable=True),
    Stage("viewer", "web viewer: a static CesiumJS site of the buildings (3D Tiles), cloud, orthophoto and wind "
                    "rasters, offline", ViewerConfig, ("run", "order?"), ("index.html", "site.json", "tiles/",
                                                                           "Cesium/"), run_viewer, viewer_line),
    Stage("report", "HTML run report: the stage table, pictures of every stage's results, per-building tables",
          ReportConfig, ("run", "order?"), ("index.html", "img/"), run_report, report_line),
]}
