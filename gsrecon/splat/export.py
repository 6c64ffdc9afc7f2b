"""``gsrecon export``: a dense coloured cloud, a true orthophoto and a DSM from fitted blocks.

Dense cloud, two sources:

* ``centres`` (the splatting paper's export): per block, the Gaussian centres whose opacity and
  largest scale pass the filters, colour from the SH DC term, normal from the shortest axis
  (turned up); optionally ``disc_samples`` extra points per Gaussian on its disc (the two
  largest axes, within one sigma).
* ``depth`` (default): per training view, the depth and normal rendered from the fitted
  Gaussians, refined by the same plane propagation training uses
  (:mod:`gsrecon.splat.propagation`, which keeps a pixel only where at least two source views
  confirm its plane photometrically), back-projected; a point is kept when the refined depth of
  at least ``min_views`` of its ``n_neighbours`` nearest views agrees with it within
  ``consistency_rel`` (multi-view geometric consistency, as in MVS depth fusion); colour from
  the image pixel, normal from the propagated plane. The depth maps are rendered at twice the
  training resolution by default (``downscale``).

Either way each block is cropped to its core box (so overlaps are not doubled; sides on the
scene's outer edge stay open, :func:`crop_box`) and the blocks are merged.

Orthophoto and DSM: the merged Gaussians rendered with an orthographic camera looking straight
down, in the package raster convention (:class:`gsrecon.core.frames.RasterGrid`), in tiles so
memory stays bounded; DSM = camera height minus the alpha-normalised depth; NaN where the
accumulated opacity is below ``min_alpha``.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import write_json
from gsrecon.core.io.clouds import PointCloud, write_cloud
from gsrecon.core.io.rasters import write_geotiff
from gsrecon.core.parallel import ParallelConfig, map_ordered
from gsrecon.core.runtime import configure_threads, progress
from gsrecon.splat.artifacts import crop_box, load_block_gaussians, merged_gaussians, model_crs, read_blocks, read_fit
from gsrecon.splat.config import ExportConfig, OrthoConfig, PropagationConfig
from gsrecon.splat.device import resolve_device
from gsrecon.splat.losses import depth_to_points, expected_depth
from gsrecon.splat.projection import quat_to_rotmat
from gsrecon.splat.propagation import covering_sources, nearest_sources, propagate
from gsrecon.splat.rasterizer import rasterize
from gsrecon.splat.views import load_views

log = logging.getLogger(__name__)

MIN_CONFIRMED = 0.5    # a block whose propagation confirms less than this share of its rendered pixels is warned of
# (well-fitted blocks of the synthetic towns: 72-88 %; the demo's rough blocks of docs/benchmarks.md: 25 %)


def gaussian_points(g, origin, cfg: ExportConfig) -> PointCloud:
    """Filtered centres (plus disc samples) of one block's Gaussians as a georeferenced cloud."""
    import torch

    with torch.no_grad():
        s = g.scales
        keep = (g.opacities >= cfg.min_opacity) & (s.max(dim=-1).values <= cfg.max_scale_m)
        means, s = g.means[keep].double(), s[keep].double()
        R = quat_to_rotmat(g.quats[keep]).double()
        order = torch.argsort(s, dim=-1)
        n = torch.gather(R, 2, order[:, None, :1].expand(-1, 3, 1))[..., 0]
        n = torch.where(n[:, 2:3] < 0, -n, n)
        rgb = g.rgb[keep].double()
        pts, nrm, col = [means], [n], [rgb]
        if cfg.disc_samples:
            gen = torch.Generator().manual_seed(cfg.seed)
            a = torch.gather(R, 2, order[:, None, 2:3].expand(-1, 3, 1))[..., 0]
            b = torch.gather(R, 2, order[:, None, 1:2].expand(-1, 3, 1))[..., 0]
            sa = torch.gather(s, 1, order[:, 2:3])
            sb = torch.gather(s, 1, order[:, 1:2])
            for _ in range(cfg.disc_samples):
                r = torch.sqrt(torch.rand(len(means), 1, generator=gen, dtype=torch.float64))
                t = torch.rand(len(means), 1, generator=gen, dtype=torch.float64) * 2 * np.pi
                pts.append(means + a * sa * r * torch.cos(t) + b * sb * r * torch.sin(t))
                nrm.append(n)
                col.append(rgb)
        xyz = torch.cat(pts).numpy() + origin
        normals = torch.cat(nrm).numpy().astype(np.float32)
        rgb8 = np.round(torch.cat(col).numpy() * 255).astype(np.uint8)
    return PointCloud(xyz, {"rgb": rgb8, "normals": normals})


def block_views(fit: dict, block: dict, downscale: int = 0):
    """The training views of a fitted block, with the images down-sampled by ``downscale`` (0:
    half the training down-sampling, at most full resolution: the Gaussians render finer than
    they were trained, and the propagation then matches patches of the finer images)."""
    blocks = read_blocks(fit["blocks_json"])
    src = next((b for b in blocks["blocks"] if b["id"] == block["block_id"]), None)
    if src is None:
        raise InputDataError(f"{fit['blocks_json']}: block {block['block_id']} is missing")
    cfg = fit["config"]
    holdout = set(fit.get("holdout", []))
    train = sorted(n for n in src["images"] if n not in holdout)
    return load_views(blocks["sfm"], train, downscale=downscale or max(1, cfg["downscale"] // 2),
                      origin=np.asarray(block["origin"]))


def box_region(depth, alpha, view, box, margin_m: float):
    """Pixels [H, W] of ``view`` whose rendered surface (``depth`` [H, W, 1], ``alpha``) lies within
    ``margin_m`` of ``box`` (xmin, ymin, xmax, ymax; sides may be infinite) in x and y (the view's frame).
    Where nothing was rendered (alpha <= 0.5) the surface may lie anywhere in the depths rendered
    elsewhere in the view: such a pixel is kept when its ray between those depths may pass near the box."""
    import torch

    rendered = alpha[..., 0] > 0.5
    if not rendered.any():
        return torch.ones_like(rendered)
    z = depth[..., 0][rendered]
    x, y = [], []
    for zz in (depth, torch.full_like(depth, float(z.min())), torch.full_like(depth, float(z.max()))):
        X = (depth_to_points(zz, view.K) - view.viewmat[:3, 3]) @ view.viewmat[:3, :3]   # camera -> world
        x.append(X[..., 0])
        y.append(X[..., 1])
    # rendered: the surface point; else the extent in x and y of the ray's segment between those depths
    lo_x = torch.where(rendered, x[0], torch.minimum(x[1], x[2]))
    hi_x = torch.where(rendered, x[0], torch.maximum(x[1], x[2]))
    lo_y = torch.where(rendered, y[0], torch.minimum(y[1], y[2]))
    hi_y = torch.where(rendered, y[0], torch.maximum(y[1], y[2]))
    return ((hi_x >= box[0] - margin_m) & (lo_x <= box[2] + margin_m) & (hi_y >= box[1] - margin_m)
            & (lo_y <= box[3] + margin_m))


def depth_points(g, views, cfg: ExportConfig, box=None) -> PointCloud:
    """Multi-view consistent points of the propagated depth maps of ``views`` (local frame). With ``box``
    (the local frame's crop box), each depth map is propagated only where its rendered surface lies within
    ``cfg.crop_margin_m`` of the box (:func:`box_region`): a view of several blocks is then searched about
    once in all, not once per block."""
    return counted_depth_points(g, views, cfg, box)[0]


def counted_depth_points(g, views, cfg: ExportConfig, box=None) -> tuple[PointCloud, float | None]:
    """:func:`depth_points`, and the share of the rendered pixels searched (alpha > 0.5, in the box's region)
    that the propagation confirmed (None: none rendered). A fit whose depth is rough (Gaussians that render
    the colours but no one surface) has its planes confirmed at few pixels, and its cloud is sparse."""
    import torch

    pc = PropagationConfig(passes=cfg.passes, search=cfg.search, n_sources=cfg.n_sources,
                           min_consistent=cfg.min_consistent, cost_sources=cfg.cost_sources)
    gen = torch.Generator().manual_seed(cfg.seed)
    maps, neighbours = [], []
    dev = resolve_device(cfg.device)
    g = g.to(dev)
    views = [v.to(dev) for v in views]

    def sources(v, k, d, alpha, times):
        if cfg.sources == "covering":
            return covering_sources(v, views, k, d, alpha, times=times)
        return nearest_sources(v, views, k)

    rendered_px = confirmed_px = 0
    with torch.no_grad():
        for v in progress(views, desc="depth maps", unit="view"):
            r = g.render(v)
            d = expected_depth(r.depth, r.alpha)
            region = None if box is None else box_region(d, r.alpha, v, box, cfg.crop_margin_m)
            p = propagate(v, d, r.normal, r.alpha, sources(v, pc.n_sources, d, r.alpha, pc.min_consistent), pc,
                          gen, region)
            drawn = r.alpha[..., 0] > 0.5
            if region is not None:
                drawn &= region
            rendered_px += int(drawn.sum())
            confirmed_px += int((p.valid & drawn).sum())
            maps.append((p.depth, p.normal @ v.viewmat[:3, :3], p.valid))
            neighbours.append(sources(v, cfg.n_neighbours, d, r.alpha, cfg.min_views))
        index = {v.name: k for k, v in enumerate(views)}
        xyz, nrm, rgb = [], [], []
        for i, v in enumerate(views):
            depth, normal, valid = maps[i]
            sub = torch.zeros_like(valid)
            sub[::cfg.pixel_stride, ::cfg.pixel_stride] = True
            on = valid & sub
            if not on.any():
                continue
            P = depth_to_points(depth[..., None], v.K)[on]
            X = (P - v.viewmat[:3, 3]) @ v.viewmat[:3, :3]                  # camera -> world
            agree = torch.zeros(len(X), dtype=torch.int64, device=dev)
            for s in neighbours[i]:
                j = index[s.name]
                c = X @ s.viewmat[:3, :3].T + s.viewmat[:3, 3]
                z = c[:, 2]
                uv = c @ s.K.T
                u = torch.floor(uv[:, 0] / z.clamp_min(1e-6)).long()
                w = torch.floor(uv[:, 1] / z.clamp_min(1e-6)).long()
                inside = (z > 0) & (u >= 0) & (u < s.width) & (w >= 0) & (w < s.height)
                dj = torch.zeros_like(z)
                dj[inside] = maps[j][0][w[inside], u[inside]]
                agree += (inside & (dj > 0) & ((z - dj).abs() < cfg.consistency_rel * dj)).long()
            keep = agree >= cfg.min_views
            xyz.append(X[keep].double().cpu())
            n = normal[on][keep]
            nrm.append(torch.where(n[:, 2:3] < 0, -n, n).cpu())
            rgb.append(v.image[on][keep].cpu())
    share = confirmed_px / rendered_px if rendered_px else None
    if not xyz:
        return PointCloud(np.zeros((0, 3)), {"rgb": np.zeros((0, 3), np.uint8),
                                             "normals": np.zeros((0, 3), np.float32)}), share
    return PointCloud(torch.cat(xyz).numpy(), {"rgb": np.round(torch.cat(rgb).numpy() * 255).astype(np.uint8),
                                               "normals": torch.cat(nrm).numpy().astype(np.float32)}), share


def crop_to_box(cloud: PointCloud, box) -> PointCloud:
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    return cloud.subset((x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3]))


@dataclasses.dataclass
class ExportResult:
    n_points: int
    per_block: dict[str, int]
    path: pathlib.Path
    confirmed: dict[str, float] = dataclasses.field(default_factory=dict)   # depth export: per block,
    # the share of its rendered pixels the propagation confirmed (:func:`counted_depth_points`)


def block_cloud(task: tuple) -> tuple[PointCloud, float | None]:
    """The georeferenced cloud of one fitted block ``(fit, block, cfg)`` (see :func:`export_dense`), and the
    share of its rendered pixels confirmed (None for the centres)."""
    fit, b, cfg = task
    configure_threads()
    if cfg.source == "centres":
        g, origin = load_block_gaussians(fit, b, crop=cfg.crop)
        return gaussian_points(g, origin, cfg), None
    g, origin = load_block_gaussians(fit, b, crop=False)   # views see beyond the core box
    box = crop_box(b, fit["blocks"]) if cfg.crop else None
    local = None                                            # the box in the block's frame
    if box is not None and cfg.crop_margin_m is not None:
        local = [box[0] - origin[0], box[1] - origin[1], box[2] - origin[0], box[3] - origin[1]]
    c, share = counted_depth_points(g, block_views(fit, b, cfg.downscale), cfg, local)
    c = PointCloud(c.xyz + origin, c.fields)
    return (crop_to_box(c, box) if cfg.crop else c), share


def warn_unconfirmed(confirmed: dict[str, float], fit_dir) -> None:
    """A warning for each block whose propagation confirmed less than :data:`MIN_CONFIRMED` of its rendered
    pixels (its cloud is sparse where the surface is)."""
    for k, share in confirmed.items():
        if share < MIN_CONFIRMED:
            log.warning("%s: the export confirmed only %.0f %% of block %s's rendered pixels (a well-fitted block: "
                        "70 to 90 %%): the fit's depth there is rough, the Gaussians render the photos' colours but "
                        "no one surface, and its dense cloud is sparse. Fit the block again (gsrecon fit --block %s "
                        "--restart, with another seed: --set seed=1, or more iterations)", fit_dir, 100 * share, k, k)


def export_dense(fit_dir, out, cfg: ExportConfig = ExportConfig()) -> ExportResult:
    """Merge the fitted blocks of ``fit_dir`` into one dense cloud at ``out`` (.ply, .las, .laz). The depth
    export runs ``cfg.workers`` blocks at once in worker processes (:func:`gsrecon.core.parallel.map_ordered`,
    the same clouds in block order)."""
    fit = read_fit(fit_dir)
    workers = min(cfg.workers, len(fit["blocks"])) if cfg.source == "depth" else 1
    done = map_ordered(block_cloud, [(fit, b, cfg) for b in fit["blocks"]],
                       ParallelConfig(workers=workers, chunk=1), desc="exporting blocks" if workers > 1 else "",
                       unit="block")
    clouds = [c for c, _ in done]
    per_block = {b["block_id"]: len(c) for b, c in zip(fit["blocks"], clouds)}
    confirmed = {b["block_id"]: share for b, (_, share) in zip(fit["blocks"], done) if share is not None}
    warn_unconfirmed(confirmed, fit_dir)
    xyz = np.concatenate([c.xyz for c in clouds])
    if len(xyz) == 0:
        raise InputDataError(f"{fit_dir}: no Gaussian passes the export filters (min_opacity "
                             f"{cfg.min_opacity}, max_scale_m {cfg.max_scale_m})")
    cloud = PointCloud(xyz, {k: np.concatenate([c.fields[k] for c in clouds]) for k in ("rgb", "normals")},
                       crs=model_crs(fit))
    write_cloud(out, cloud)
    return ExportResult(len(cloud), per_block, pathlib.Path(out), confirmed)


def render_ortho(gaussians, origin, grid, cfg: OrthoConfig = OrthoConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render ``grid`` (a :class:`RasterGrid` in the georeferenced frame) from above: returns the
    orthophoto [H, W, 3] uint8, the DSM [H, W] float32 (NaN where empty) and alpha [H, W]."""
    import torch

    with torch.no_grad():
        zc = float(gaussians.means[:, 2].max()) + 10.0
        x0 = float(grid.x0 - origin[0])
        y0 = float(grid.y0 - origin[1])
        # camera x = world x, camera y = -world y (image rows go south), camera z = -world z
        vm = torch.tensor([[1.0, 0, 0, -x0], [0, -1.0, 0, y0], [0, 0, -1.0, zc], [0, 0, 0, 1]], dtype=torch.float32)
        ortho = np.zeros((grid.height, grid.width, 3), np.uint8)
        dsm = np.full((grid.height, grid.width), np.nan, np.float32)
        alpha = np.zeros((grid.height, grid.width), np.float32)
        T = cfg.tile_px
        colors = gaussians.colors(None, 0)
        for r0 in range(0, grid.height, T):
            for c0 in range(0, grid.width, T):
                h, w = min(T, grid.height - r0), min(T, grid.width - c0)
                K = torch.tensor([[1 / grid.gsd_m, 0, -c0], [0, 1 / grid.gsd_m, -r0], [0, 0, 1.0]], dtype=torch.float32)
                res = rasterize(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors,
                                vm, K, w, h, camera_model="ortho", tile_size=cfg.tile_size)
                a = res.alpha[..., 0].numpy()
                col = (res.color / res.alpha.clamp_min(1e-6)).clamp(0, 1).numpy()
                d = expected_depth(res.depth, res.alpha)[..., 0].numpy()
                on = a >= cfg.min_alpha
                ortho[r0:r0 + h, c0:c0 + w] = np.where(on[..., None], np.round(col * 255), 0).astype(np.uint8)
                dsm[r0:r0 + h, c0:c0 + w] = np.where(on, zc - d + origin[2], np.nan)
                alpha[r0:r0 + h, c0:c0 + w] = a
    return ortho, dsm, alpha


def export_ortho(fit_dir, out_dir, cfg: OrthoConfig = OrthoConfig(), bounds=None) -> dict:
    """Write ``out_dir/ortho.tif`` and ``out_dir/dsm.tif`` covering ``bounds`` (xmin, ymin, xmax,
    ymax; default the union of the blocks' core boxes)."""
    fit = read_fit(fit_dir)
    if bounds is None:
        boxes = np.array([b["core_box"] for b in fit["blocks"]])
        bounds = (boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max())
    grid = RasterGrid.covering(*bounds, cfg.gsd_m)
    g, origin = merged_gaussians(fit)
    ortho, dsm, alpha = render_ortho(g, origin, grid, cfg)
    out_dir = pathlib.Path(out_dir)
    crs = model_crs(fit)
    write_geotiff(out_dir / "ortho.tif", ortho, grid, crs=crs)
    write_geotiff(out_dir / "dsm.tif", dsm, grid, crs=crs, nodata=float("nan"))
    info = {"grid": grid.to_json(), "gsd_m": cfg.gsd_m, "coverage": float((alpha >= cfg.min_alpha).mean()),
            "config": dataclasses.asdict(cfg)}
    write_json(out_dir / "ortho.json", info)
    return info
