"""The stage table: every stage of the package as one :class:`~gsrecon.pipeline.stage.Stage` entry, with its
config, inputs, outputs, summary line and where its ``run`` is, the function that ``gsrecon STAGE`` and
``gsrecon run`` both call. A ``run`` reads its inputs, calls the stage's library function, writes its files in
its folder and returns a :class:`~gsrecon.pipeline.stage.StageReport`; the runs are in
:mod:`gsrecon.pipeline.runs`, imported when their stage runs. Scoring against a truth is the pipeline's
(:mod:`gsrecon.pipeline.scores`), not the stage's."""

from __future__ import annotations

from gsrecon.cfd.config import CfdConfig
from gsrecon.fusion.chain import FusionConfig
from gsrecon.geom.buildings import BuildingsConfig
from gsrecon.geom.canopy import CanopyConfig
from gsrecon.geom.ground import GroundConfig
from gsrecon.pipeline.stage import Stage, StageReport
from gsrecon.report.config import ReportConfig
from gsrecon.seg.config import SegmentConfig
from gsrecon.sfm.colmap import SfmConfig
from gsrecon.sfm.partition import PartitionConfig
from gsrecon.splat.config import ExportConfig, FitConfig, quality_config
from gsrecon.synth.config import SynthConfig, preset
from gsrecon.viewer.config import ViewerConfig

RUNS = "gsrecon.pipeline.runs"


def _synth_line(r: StageReport) -> str:
    s = r.summary
    return (f"synthetic town ({s['preset']}, seed {s['seed']}): {s['n_images']} images, {s['n_buildings']} buildings, "
            f"{s['n_trees']} trees, {s['n_als_points']} ALS points, {s['n_tls_points']} TLS points")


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


def _partition_line(r: StageReport) -> str:
    s = r.summary
    return f"{s['usable']} of {s['blocks']} blocks usable; {s['outliers']} outlier points removed"


def _fit_line(r: StageReport) -> str:
    s = r.summary
    psnr = s.get("test_psnr_db")
    held = f"held-out PSNR {psnr:.1f} dB" if psnr is not None else "no held-out views"
    return f"{s['fitted']}/{s['blocks']} blocks, {s['gaussians']} Gaussians, {held} ({s['quality']})"


def _export_line(r: StageReport) -> str:
    s, parts = r.summary, []
    if "points" in s:
        conf = s.get("confirmed") or {}
        blocks = [f"{k}: {v}" + (f", {conf[k]:.0%} confirmed" if conf.get(k) is not None else "")
                  for k, v in s["per_block"].items()]
        parts.append(f"dense cloud {s['points']} points ({'; '.join(blocks)})")
    if "ortho_grid" in s:
        g = s["ortho_grid"]
        parts.append(f"orthophoto + DSM {g['width']}x{g['height']} px at {g['gsd_m']} m, "
                     f"{s['ortho_coverage']:.0%} covered")
    return "; ".join(parts)


def _segment_line(r: StageReport) -> str:
    s = r.summary
    return (f"segmented {s['width']}x{s['height']} px with {s['runtime']} ({s['mpix_per_s']:.2f} MPix/s); "
            f"tree share {s['tree_fraction']:.1%}")


def _canopy_line(r: StageReport) -> str:
    s = r.summary
    how = "the cloud's classes" if s["classes"]["used"] else f"the point rule ({s['classes']['reason']})"
    return (f"canopy {s['canopy_share']:.1%} of the {s['valid_share']:.0%} of the orthophoto labelled, by {how}; "
            f"point spacing {s['spacing_m']} m")


def _ground_line(r: StageReport) -> str:
    s, p = r.summary, r.summary["parameters"]
    head = f"ground {s['ground']} / {s['points']} points ({100 * s['ground_share']:.1f} %), low noise {s['low_noise']}"
    if s.get("classes_used"):
        return f"{head}; the cloud's own classes ({s['classes']})"
    return (f"{head}; spacing {p['spacing_m']:.2f} m -> cloth {p['cloth_resolution_m']:.2f} m, "
            f"rigidness {p['rigidness']}")


def _buildings_line(r: StageReport) -> str:
    s = r.summary
    return (f"{s['method']}: {s['models']} models ({s['valid']} valid solids, {s['lod22']} LoD2.2; {s['ok']} ok, "
            f"{s['fallback']} fallback, {s['poor_fit']} poor fit) of {s['candidates']} candidates; classes: "
            f"{'used' if s['classes_used'] else 'not used'} ({s['classes']})")


def _fusion_line(r: StageReport) -> str:
    s = r.summary
    return (f"scan registered ({s['coarse']} + ICP: RMSE {s['icp_rmse_m']:.3f} m, fitness {s['icp_fitness']:.2f}), "
            f"fused {s['fused_points']} points (scan {s['kept_per_source']['tls']}, UAV {s['kept_per_source']['uav']}), "
            f"mesh {s['mesh_triangles']} triangles")


def _cfd_line(r: StageReport) -> str:
    s = r.summary
    return (f"{s['directions']} wind direction(s) around {s['buildings']} buildings (H {s['tallest_m']} m): "
            f"up to {s['cells']} cells, {s['converged']} converged, residuals down >= "
            f"{s['residual_drop_min_orders']} orders, speed ratio up to {s['ratio_max']}")


def _viewer_line(r: StageReport) -> str:
    s = r.summary
    return f"{len(s['layers'])} layers ({', '.join(s['layers'])}) -> {s['site']}/index.html; serve: {s['serve']}"


def _report_line(r: StageReport) -> str:
    s = r.summary
    return f"{s['figures']} figures of {s['stages']} stages -> {s['page']}"



STAGES: dict[str, Stage] = {s.name: s for s in [
    Stage("synth", "synthetic UAV town + ground truth", SynthConfig, (), ("images/", "cameras.json", "ortho/",
          "lidar/", "gt/"), f"{RUNS}.town:run_synth", _synth_line, preset=("preset", preset)),
    Stage("check", "ground-truth validity (CityJSON schema, watertight solids, outputs present)", None, ("synth",),
          ("check.json",), f"{RUNS}.town:run_check", lambda r: "ok" if r.summary["ok"] else "FAILED"),
    Stage("sfm", "pycolmap SfM, georeferencing", SfmConfig, ("images", "cameras?", "gcps?"),
          ("sfm.json", "sparse/"), f"{RUNS}.sfm:run_sfm_stage", _sfm_line),
    Stage("partition", "block partition", PartitionConfig, ("sfm",), ("blocks.json",), f"{RUNS}.sfm:run_partition",
          _partition_line),
    Stage("fit", "per-block Gaussian splatting (Lightning, densification, GaussianPro propagation)", FitConfig,
          ("blocks", "images?"), ("fit.json", "BLOCK/gaussians.ply"), f"{RUNS}.splat:run_fit", _fit_line,
          preset=("quality", quality_config), resumable=True),
    Stage("export", "dense cloud, true orthophoto and DSM from the fitted blocks", ExportConfig, ("fit",),
          ("dense.ply", "ortho.tif", "dsm.tif", "ortho.json"), f"{RUNS}.splat:run_export", _export_line),
    Stage("segment", "tree mask of an orthophoto (U-Net, ONNX Runtime)", SegmentConfig, ("ortho", "model", "crs?"),
          ("trees.tif",), f"{RUNS}.segment:run_segment", _segment_line),
    Stage("canopy", "tree-canopy labels from classified lidar on an orthophoto's grid (U-Net training labels)",
          CanopyConfig, ("cloud", "ortho"), ("canopy.tif", "report.json"), f"{RUNS}.clouds:run_canopy", _canopy_line),
    Stage("ground", "ground filter (CSF + levelling + DTM re-test) and DTM", GroundConfig, ("cloud", "crs?"),
          ("ground.las", "dtm.tif", "dsm.tif", "report.json", "report.md"), f"{RUNS}.clouds:run_ground", _ground_line),
    Stage("buildings", "building solids on the ground result (LoD2.2 over the roof planes' partition, LoD1.2 "
                       "boxes where that fails; LoD1.3 stepped blocks)", BuildingsConfig,
          ("cloud", "ground?", "tree_mask?", "tree_mask_grid?", "ortho?", "ortho_grid?", "crs?", "footprints?",
           "footprint_id?"),
          ("buildings.city.json", "buildings.obj", "buildings.stl", "footprints.geojson", "planes.json",
           "report.json"), f"{RUNS}.clouds:run_buildings", _buildings_line),
    Stage("fusion", "terrestrial scan registered onto the UAV cloud (pairs, one CRS, or features + ICP), fused, "
                    "meshed", FusionConfig, ("tls", "uav", "pairs?", "crs?"),
          ("transform.json", "registered.ply", "fused.ply", "mesh.EXT", "report.json"), f"{RUNS}.fusion:run_fusion", _fusion_line),
    Stage("cfd", "urban wind: OpenFOAM cases per wind direction (best-practice domain on the DTM's terrain, "
                 "k-omega SST or k-epsilon with canopy sources), meshed, checked, solved; speed ratios at "
                 "pedestrian level, kriged", CfdConfig, ("buildings", "dtm?", "trees?", "tree_mask?", "dsm?", "wind?", "ortho?"),
          ("cfd.json",), f"{RUNS}.cfd:run_cfd", _cfd_line, issue="#24", resumable=True),
    Stage("viewer", "web viewer: a static CesiumJS site of the buildings (3D Tiles), cloud, orthophoto and wind "
                    "rasters, offline", ViewerConfig, ("run", "order?"), ("index.html", "site.json", "tiles/",
                                                                           "Cesium/"), f"{RUNS}.seeing:run_viewer", _viewer_line),
    Stage("report", "HTML run report: the stage table, pictures of every stage's results, per-building tables",
          ReportConfig, ("run", "order?"), ("index.html", "img/"), f"{RUNS}.seeing:run_report", _report_line),
]}
