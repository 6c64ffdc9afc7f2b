"""The viewer site of a run: a static folder with CesiumJS (copied from the npm package), the buildings and
the dense cloud as 3D Tiles 1.1, the orthophoto and the wind-speed ratio rasters as imagery overlays (PNG
on a longitude/latitude grid), ``site.json`` (layers, building attributes, placement) and the page. It
needs no token and no network: the globe's imagery is Cesium's own NaturalEarthII, the terrain the
ellipsoid."""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import shutil

import matplotlib
import numpy as np
import shapely

from gsrecon.core.crs import read_sidecar
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import write_json, write_text
from gsrecon.core.io.cityjson import read_cityjson
from gsrecon.core.io.clouds import read_cloud
from gsrecon.core.io.rasters import read_raster, sample_nearest, to_rgb8, write_image
from gsrecon.core.run_folder import RunFolder
from gsrecon.viewer.config import ViewerConfig, find_cesium
from gsrecon.viewer.page import APP_JS, INDEX_HTML
from gsrecon.viewer.place import Placement
from gsrecon.viewer.tiles import SURFACE_RGBA, buildings_glb, points_glb, write_tileset

log = logging.getLogger(__name__)

CLOUD_STEPS = (("export", "dense.ply"), ("fusion", "fused.ply"), ("ground", "ground.las"),
               ("uav-ground", "ground.las"))


@dataclasses.dataclass
class SiteResult:
    site: pathlib.Path
    layers: list[dict]
    note: str

    def summary(self) -> dict:
        return {"site": str(self.site), "layers": [lyr["name"] for lyr in self.layers],
                "buildings": sum(len(lyr.get("features", [])) for lyr in self.layers), "placement": self.note}


# ASPRS classes: ground, low/medium/high vegetation, building, water; the rest grey
CLASS_RGB = {2: (166, 118, 72), 3: (140, 200, 90), 4: (70, 160, 60), 5: (30, 110, 40), 6: (214, 39, 40),
             9: (60, 120, 220)}


def class_colours(classes: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 colours of ASPRS classes (:data:`CLASS_RGB`, grey for the others)."""
    out = np.full((len(classes), 3), 170, np.uint8)
    for k, rgb in CLASS_RGB.items():
        out[np.asarray(classes) == k] = rgb
    return out


def _run_crs(building_files: list[pathlib.Path], ortho):
    """The CRS of the buildings (their sidecar), else of the orthophoto (a Raster or None)."""
    for f in building_files:
        crs = read_sidecar(f)
        if crs is not None:
            return crs
    return ortho.crs if ortho is not None else None


def _ground_height(rf: RunFolder, solids) -> float:
    for _, dtm in rf.each("dtm.tif"):
        z = read_raster(dtm).array.astype(float)
        if np.isfinite(z).any():
            return float(np.nanmedian(z))
    if solids:
        return float(np.percentile(np.concatenate([b.vertices[:, 2] for b in solids]), 1))
    return 0.0


def _probe(b, placement: Placement) -> list[float] | None:
    """A point on the building's largest roof face (its centroid, in ENU): where its colour must show."""
    best, area = None, 0.0
    for face, sem in zip(b.faces, b.semantics):
        if sem != "RoofSurface":
            continue
        ring = b.vertices[face[0]]
        a = 0.5 * abs(np.dot(ring[:, 0], np.roll(ring[:, 1], -1)) - np.dot(ring[:, 1], np.roll(ring[:, 0], -1)))
        if a > area:
            best, area = ring, a
    if best is None:
        return None
    poly = shapely.Polygon(best[:, :2])
    p = poly.representative_point() if poly.is_valid else shapely.Point(best[:, :2].mean(axis=0))
    z = float(best[np.argmin(np.hypot(best[:, 0] - p.x, best[:, 1] - p.y)), 2])
    # the height of the roof plane at p, from the ring's plane
    c = best.mean(axis=0)
    n = np.cross(best[1] - best[0], best[2] - best[0])
    if abs(n[2]) > 1e-9:
        z = float(c[2] - (n[0] * (p.x - c[0]) + n[1] * (p.y - c[1])) / n[2])
    return placement.to_enu(np.array([[p.x, p.y, z]]))[0].round(3).tolist()


def _attributes(b) -> dict:
    a = b.attributes
    return {"id": b.id, "lod": b.lod, "height_m": a.get("measuredHeight"), "roof_rmse_m": a.get("rmse_m"),
            "status": a.get("status"), "method": a.get("method")}


def overlay(raster, placement: Placement, path: pathlib.Path, rgba, max_px: int) -> list[float]:
    """``raster`` resampled (nearest) onto a longitude/latitude grid and written as the PNG ``path``, its
    colours from ``rgba(values) -> [N, 4] uint8``; returns its rectangle [west, south, east, north] (deg)."""
    g = raster.grid
    corners = np.array([[g.x0, g.y0], [g.x0 + g.width * g.gsd_m, g.y0], [g.x0, g.y0 - g.height * g.gsd_m],
                        [g.x0 + g.width * g.gsd_m, g.y0 - g.height * g.gsd_m]])
    ll = placement.lonlat(corners)
    w, s, e, n = ll[:, 0].min(), ll[:, 1].min(), ll[:, 0].max(), ll[:, 1].max()
    aspect = (n - s) / ((e - w) * np.cos(np.radians((n + s) / 2)))
    width = int(min(max_px, max(g.width, g.height)) if aspect <= 1 else round(min(max_px, max(g.width, g.height)) / aspect))
    height = max(1, int(round(width * aspect)))
    lon = w + (np.arange(width) + 0.5) * (e - w) / width
    lat = n - (np.arange(height) + 0.5) * (n - s) / height
    LON, LAT = np.meshgrid(lon, lat)
    xy = placement.from_lonlat(np.column_stack([LON.ravel(), LAT.ravel()]))
    values, inside = sample_nearest(raster, xy[:, 0], xy[:, 1])
    out = np.zeros((width * height, 4), np.uint8)
    out[inside] = rgba(values)
    write_image(path, out.reshape(height, width, 4))
    return [float(w), float(s), float(e), float(n)]


def _ortho_rgba(values: np.ndarray) -> np.ndarray:
    rgb = to_rgb8(values[:, None] if values.ndim == 2 else values[:, None, None])[:, 0]
    return np.column_stack([rgb, np.full(len(rgb), 255, np.uint8)])


def _ratio_rgba(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    rgba = (matplotlib.colormaps["viridis"](np.clip(np.nan_to_num(v) / 1.5, 0, 1)) * 255).astype(np.uint8)
    rgba[:, 3] = np.where(np.isfinite(v), 200, 0)
    return rgba


def write_site(run_dir, out, cfg: ViewerConfig = ViewerConfig(), *, order=()) -> SiteResult:
    """The viewer site of the run folder ``run_dir`` in ``out``."""
    rf = RunFolder(pathlib.Path(run_dir), tuple(order))
    cesium = find_cesium(cfg.cesium)
    out = pathlib.Path(out)
    building_steps = [s for s in rf.steps if rf.file(s, "buildings.city.json")]
    building_files = [rf.file(s, "buildings.city.json") for s in building_steps]
    cloud = next((rf.file(s, f) for s, f in CLOUD_STEPS if rf.file(s, f)), None)
    ortho_path = rf.orthophoto()
    ortho = read_raster(ortho_path) if ortho_path is not None else None     # read once: placement, overlay
    ratios = sorted(rf.root.glob("*/ratio_*.tif"))
    if not building_files and cloud is None and ortho is None:
        raise InputDataError(f"{rf.root}: nothing to show: no buildings, cloud or orthophoto in the run folder")
    solids = {s: read_cityjson(f) for s, f in zip(building_steps, building_files)}
    every = [b for bs in solids.values() for b in bs]
    xy = np.concatenate([b.vertices[:, :2] for b in every]) if every else None
    if xy is None:
        xy = read_cloud(cloud).xyz[:, :2] if cloud is not None else None
    if xy is None:
        g = ortho.grid
        xy = np.array([[g.x0, g.y0 - g.height * g.gsd_m], [g.x0 + g.width * g.gsd_m, g.y0]])
    centre = tuple(float(v) for v in (xy.min(axis=0) + xy.max(axis=0)) / 2)
    placement = Placement(_run_crs(building_files, ortho), centre, _ground_height(rf, every))
    for sub in ("tiles", "overlays"):
        shutil.rmtree(out / sub, ignore_errors=True)
    layers = []
    for k, (step, bs) in enumerate(solids.items()):
        if not bs:
            continue
        folder = out / "tiles" / step
        folder.mkdir(parents=True, exist_ok=True)
        bounds = buildings_glb(bs, placement, folder / "buildings.glb")
        write_tileset(folder / "tileset.json", "buildings.glb", bounds, placement.transform())
        layers.append({"name": f"buildings ({step})", "kind": "tiles", "url": f"tiles/{step}/tileset.json",
                       "show": k == 0, "features": [{**_attributes(b), "probe_enu": _probe(b, placement)}
                                                    for b in bs]})
    if cloud is not None:
        c = read_cloud(cloud)
        idx = np.sort(np.random.default_rng(0).choice(len(c), cfg.max_points, replace=False)) \
            if len(c) > cfg.max_points else np.arange(len(c))
        rgb = c.fields.get("rgb")
        if rgb is None and "classification" in c.fields:       # a lidar without colours: by its classes
            rgb = class_colours(c.fields["classification"])
        folder = out / "tiles" / "cloud"
        folder.mkdir(parents=True, exist_ok=True)
        bounds = points_glb(c.xyz[idx], rgb[idx] if rgb is not None else None, placement, folder / "cloud.glb")
        write_tileset(folder / "tileset.json", "cloud.glb", bounds, placement.transform())
        layers.append({"name": f"cloud ({cloud.parent.name}/{cloud.name}, {len(idx)} of {len(c)} points)",
                       "kind": "tiles", "url": "tiles/cloud/tileset.json", "show": not layers})
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    if ortho is not None:
        rect = overlay(ortho, placement, out / "overlays" / "ortho.png", _ortho_rgba, cfg.overlay_px)
        layers.append({"name": "orthophoto", "kind": "imagery", "url": "overlays/ortho.png", "rect": rect,
                       "show": True, "alpha": 1.0})
    for r in ratios:
        name = r.stem
        rect = overlay(read_raster(r), placement, out / "overlays" / f"{name}.png", _ratio_rgba, cfg.overlay_px)
        layers.append({"name": f"wind-speed ratio {name.split('_')[-1]} deg", "kind": "imagery",
                       "url": f"overlays/{name}.png", "rect": rect, "show": False, "alpha": 0.8})
    _copy_cesium(cesium, out / "Cesium")
    site = {"title": f"gsrecon: {rf.root.name}", "placement": placement.note(), "origin": list(placement.origin),
            "transform": placement.transform(), "colours": {k: list(v) for k, v in SURFACE_RGBA.items()},
            "layers": layers}
    write_json(out / "site.json", site)
    write_text(out / "app.js", APP_JS)
    write_text(out / "index.html", INDEX_HTML)
    log.info("viewer: %d layers -> %s (%s)", len(layers), out, placement.note())
    return SiteResult(out, layers, placement.note())


def _copy_cesium(src: pathlib.Path, dst: pathlib.Path) -> None:
    """CesiumJS into the site, unless the same build is there already (its Cesium.js size and time)."""
    stamp = dst / ".gsrecon-source.json"
    mark = {"source": str(src), "size": (src / "Cesium.js").stat().st_size,
            "mtime": (src / "Cesium.js").stat().st_mtime}
    if stamp.is_file() and json.loads(stamp.read_text()) == mark:
        return
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    write_json(stamp, mark)
