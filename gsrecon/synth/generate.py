"""``gsrecon synth``: write a synthetic UAV town and its ground truth to a folder.

Layout (later stages rely on these names)::

    images/*.jpg  cameras.json  scene.json
    ortho/ortho.tif ortho/ortho.json ortho/trees.png ortho/dsm.tif
    lidar/als.las lidar/tls.ply
    gt/buildings.city.json gt/planes.json gt/terrain.ply gt/trees.json gt/shrubs.json
    gt/surface.ply (seen by >= 2 cameras)  gt/surface_all.ply (every sample, with n_views)
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time

import numpy as np

from gsrecon import __version__
from gsrecon.core.config import to_dict
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.crs import SYNTH_TOWN, SYNTH_TOWN_NAME, crs_text, write_sidecar
from gsrecon.core.io.atomic import atomic_path, write_json, write_text
from gsrecon.core.io.cityjson import write_cityjson
from gsrecon.core.io.clouds import write_las, write_ply
from gsrecon.core.io.gcps import GCP_FILE, gcp_list_text
from gsrecon.core.io.rasters import write_geotiff, write_image
from gsrecon.core.parallel import ParallelConfig, map_ordered
from gsrecon.core.runtime import num_threads
from gsrecon.synth import render, scene as scene_mod, sensors, truth
from gsrecon.synth.config import SynthConfig

log = logging.getLogger(__name__)

LOCAL_FRAME = "local projected frame: x east, y north, z up, metres"

# the town a process renders photographs of: the parent's, or the one a worker built for the same config
_TOWN: dict = {}


def _photo(task: tuple[SynthConfig, int, str]) -> np.ndarray:
    """Render photograph ``i`` of the town of ``cfg`` and write it to ``path``; return which of the town's
    ground-truth surface samples the camera sees (:func:`gsrecon.synth.truth.visible_in`, bits packed by
    ``np.packbits``). The photographs are rendered in ``GSRECON_NUM_THREADS`` processes (texturing is
    single-threaded numpy); each worker builds the town and its samples once, and the same seeds give the
    same files in any number of processes."""
    cfg, i, path = task
    if _TOWN.get("cfg") != cfg:
        sc = scene_mod.build_scene(cfg)
        r = render.Renderer(sc)
        _TOWN.update(cfg=cfg, renderer=r, poses=sensors.flight_plan(sc), K=sensors.camera_matrix(sc),
                     samples=truth.surface_samples(sc, r))
    pose, K, r = _TOWN["poses"][i], _TOWN["K"], _TOWN["renderer"]
    img = r.render_image(pose.viewmat, K, cfg.image_width_px, cfg.image_height_px, cfg.supersample,
                         rng=np.random.default_rng([cfg.seed, 100, i]), noise_levels=cfg.image_noise)
    write_image(pathlib.Path(path), img, jpeg_quality=cfg.jpeg_quality)
    pts, _, nrm = _TOWN["samples"]
    seen = np.zeros(len(pts), dtype=bool)
    seen[truth.visible_in(r, pts, nrm, pose, K, cfg.image_width_px, cfg.image_height_px)[0]] = True
    return np.packbits(seen)


@dataclasses.dataclass
class SynthResult:
    out: pathlib.Path
    n_images: int
    n_buildings: int
    n_trees: int
    n_als_points: int
    n_tls_points: int
    n_surface_points: int
    timings_s: dict

    def summary(self) -> dict:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        return d


def write_ortho(sc, r, out: pathlib.Path) -> None:
    """``ortho/ortho.tif``, ``ortho/ortho.json``, ``ortho/trees.png`` (0/255) and ``ortho/dsm.tif``."""
    cfg = sc.cfg
    xmin, ymin, xmax, ymax = sc.bounds
    grid = RasterGrid.covering(xmin, ymin, xmax, ymax, cfg.ortho_gsd_m)
    z_top = float(sc.vertices[:, 2].max()) + 10.0
    ortho, dsm, sem = r.render_ortho(grid, z_top)
    write_geotiff(out / "ortho" / "ortho.tif", ortho, grid, crs=SYNTH_TOWN)
    write_json(out / "ortho" / "ortho.json", {**grid.to_json(), "frame": LOCAL_FRAME, "crs": crs_text(SYNTH_TOWN),
                                              "convention": "pixel (col, row) centre = (x0 + (col + 0.5) * gsd_m, "
                                                            "y0 - (row + 0.5) * gsd_m)"})
    trees_mask = np.isin(sem, [scene_mod.CROWN, scene_mod.TRUNK]).astype(np.uint8) * 255
    write_image(out / "ortho" / "trees.png", trees_mask)
    write_geotiff(out / "ortho" / "dsm.tif", dsm, grid, crs=SYNTH_TOWN, nodata=float("nan"))


def synthesize_ortho(cfg: SynthConfig, out: str | pathlib.Path) -> None:
    """Only the orthophoto products of the town of ``cfg`` (seconds: no photographs, no lidar)."""
    out = pathlib.Path(out)
    sc = scene_mod.build_scene(cfg)
    write_ortho(sc, render.Renderer(sc), out)


def synthesize_als(cfg: SynthConfig):
    """Only the airborne lidar of the town of ``cfg`` (a PointCloud with ASPRS classes as truth)."""
    sc = scene_mod.build_scene(cfg)
    return sensors.simulate_als(sc, render.Renderer(sc), np.random.default_rng([cfg.seed, 2]))  # as synthesize


def synthesize(cfg: SynthConfig, out: str | pathlib.Path) -> SynthResult:
    """Generate the town of ``cfg`` into ``out`` (created if missing). Deterministic in ``cfg``."""
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise InputDataError(f"{out}: output path exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def lap(name, t0):
        timings[name] = round(time.perf_counter() - t0, 3)
        return time.perf_counter()

    t = time.perf_counter()
    sc = scene_mod.build_scene(cfg)
    r = render.Renderer(sc)
    t = lap("scene", t)

    # photographs
    poses = sensors.flight_plan(sc)
    K = sensors.camera_matrix(sc)
    gps_rng = np.random.default_rng([cfg.seed, 1])
    images = []
    samples = truth.surface_samples(sc, r)
    _TOWN.update(cfg=cfg, renderer=r, poses=poses, K=K, samples=samples)
    try:
        visible = map_ordered(_photo, [(cfg, i, str(out / "images" / pose.name)) for i, pose in enumerate(poses)],
                              ParallelConfig(workers=min(num_threads(), len(poses)), chunk=1),
                              desc="rendering images", unit="img")
    finally:
        _TOWN.clear()
    n_views = np.zeros(len(samples[0]), dtype=np.uint16)
    for bits in visible:
        n_views += np.unpackbits(bits, count=len(n_views)).astype(np.uint16)
    for pose in poses:
        sigma = np.array([cfg.gps_sigma_m, cfg.gps_sigma_m, cfg.gps_sigma_z_m])
        images.append({"name": pose.name, "kind": pose.kind, "viewmat": pose.viewmat.tolist(),
                       "center": pose.center.tolist(), "gps": (pose.center + gps_rng.normal(0, sigma)).tolist()})
    write_json(out / "cameras.json", {
        "camera_model": "PINHOLE", "width": cfg.image_width_px, "height": cfg.image_height_px,
        "K": K.tolist(), "distortion": [], "frame": LOCAL_FRAME, "crs": crs_text(SYNTH_TOWN),
        "convention": "viewmat is world->camera (OpenCV: +x right, +y down, +z forward); "
                      "pixel (u, v) has its centre at (u + 0.5, v + 0.5)",
        "gps_sigma_m": [cfg.gps_sigma_m, cfg.gps_sigma_m, cfg.gps_sigma_z_m], "images": images})
    t = lap("images", t)

    # ground control: the survey and its marks in the photographs
    gcp_truth, survey = truth.control_points(sc, r, poses, K, np.random.default_rng([cfg.seed, 5]))
    if survey:
        write_text(out / GCP_FILE, gcp_list_text(SYNTH_TOWN_NAME, survey))
        write_json(out / "gt" / "gcps.json", {"frame": LOCAL_FRAME, "gcps": gcp_truth,
                                               "survey_sigma_m": [cfg.gcp_sigma_m, cfg.gcp_sigma_m, cfg.gcp_sigma_z_m],
                                               "click_sigma_px": cfg.gcp_click_sigma_px})
    t = lap("gcps", t)

    # true orthophoto, tree mask, DSM
    write_ortho(sc, r, out)
    t = lap("ortho", t)

    # lidar
    als = sensors.simulate_als(sc, r, np.random.default_rng([cfg.seed, 2]))
    als.crs = SYNTH_TOWN
    write_las(out / "lidar" / "als.las", als)
    t = lap("als", t)
    tls = sensors.simulate_tls(sc, r, np.random.default_rng([cfg.seed, 3]))
    tls.crs = SYNTH_TOWN
    write_ply(out / "lidar" / "tls.ply", tls)
    t = lap("tls", t)

    # ground truth
    gt = out / "gt"
    write_cityjson(gt / "buildings.city.json",
                   [b.solid(truth.building_attributes(b)) for b in sc.buildings],
                   metadata={"title": f"gsrecon synthetic town (preset {cfg.preset}, seed {cfg.seed})",
                             "pointOfContact": {"contactName": "gsrecon synth"}})
    write_json(gt / "planes.json", {"frame": LOCAL_FRAME, "planes": truth.roof_planes(sc)})
    write_json(gt / "trees.json", {"trees": truth.trees_json(sc)})
    write_json(gt / "shrubs.json", {"shrubs": truth.shrubs_json(sc)})
    import trimesh

    with atomic_path(gt / "terrain.ply") as tmp:
        trimesh.Trimesh(sc.terrain_vertices, sc.terrain_triangles, process=False).export(str(tmp))
    write_sidecar(gt / "terrain.ply", SYNTH_TOWN)
    surf = truth.surface_cloud(sc, r, poses, K, samples=samples, views=n_views)
    surf.crs = SYNTH_TOWN
    write_ply(gt / "surface_all.ply", surf)
    seen = surf.subset(surf.fields["n_views"] >= 2)
    write_ply(gt / "surface.ply", seen)
    t = lap("ground_truth", t)

    write_json(out / "scene.json", {
        "gsrecon_version": __version__, "config": to_dict(cfg), "frame": LOCAL_FRAME,
        "bounds": list(sc.bounds), "road_x": sc.road_x.tolist(), "road_y": sc.road_y.tolist(),
        "buildings": [{"id": b.spec.id, "roof_type": b.spec.roof_type, "footprint": b.spec.footprint,
                       "roof_material": b.spec.roof_material, "base_z": b.spec.base_z,
                       "parts": [p.kind for p in b.spec.parts]} for b in sc.buildings],
        "n_cars": len(sc.cars), "timings_s": timings,
    })
    res = SynthResult(out, len(poses), len(sc.buildings), len(sc.trees), len(als), len(tls), len(seen), timings)
    log.info("synth: %s", res.summary())
    return res
