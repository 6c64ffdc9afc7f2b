"""``gsrecon fit``: per-block Gaussian-splatting training (splatting paper, section 2.2).

For every usable block of ``blocks.json`` (or one chosen with ``block``): Gaussians initialised
from the block's sparse points, the block's images (every ``holdout_every``-th image of the whole
scene held out of every block, for evaluation), a Lightning trainer with manual optimisation (:mod:`gsrecon.splat.lightning`),
TensorBoard logs, checkpoints every ``checkpoint_every`` iterations and resume from the last one.

Output ``out/``: ``fit.json`` (per block: origin, boxes, Gaussians, held-out PSNR/SSIM, time) and
per block ``BLOCK/gaussians.ply`` (3DGS layout, georeferenced frame), ``BLOCK/metrics.json``,
``BLOCK/checkpoints/last.ckpt``, ``BLOCK/tb/`` (TensorBoard).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import pathlib
import time
import warnings
from typing import Literal


from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.atomic import read_json, write_json
from gsrecon.splat.propagation import PropagationConfig
from gsrecon.splat.strategy import DensifyConfig

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class FitConfig:
    quality: Literal["draft", "default", "high", "custom"] = "default"
    iterations: int = 3000
    downscale: int = 1                 # images down-sampled by this factor for training
    max_sh_degree: int = 3
    sh_interval: int = 1000            # SH degree raised every this many iterations
    lambda_ssim: float = 0.2
    beta_normal: float = 0.05          # weight of L_normal (0 = off)
    normal_from_iter: int = 500        # L_normal starts after this iteration
    gamma_scale: float = 1.0           # weight of L_scale (smallest scale / block extent)
    lr_means: float = 1.6e-4           # x block extent, decayed to lr_means_final
    lr_means_final: float = 1.6e-6
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3
    init_opacity: float = 0.1
    densify: DensifyConfig = dataclasses.field(default_factory=DensifyConfig)
    propagation: PropagationConfig = dataclasses.field(default_factory=lambda: PropagationConfig(interval=100))
    holdout_every: int = 8             # one image in n of the scene held out of training (0 = none), see split_views
    tile_size: int = 8
    checkpoint_every: int = 500
    log_images_every: int = 500        # TensorBoard image pairs, depth and normal (0 = never)
    seed: int = 0

    def __post_init__(self):
        if self.iterations < 1 or self.downscale < 1:
            raise ConfigError("fit: iterations >= 1 and downscale >= 1 required")
        if not 0 <= self.lambda_ssim <= 1:
            raise ConfigError(f"fit.lambda_ssim must be in [0, 1], got {self.lambda_ssim}")
        if not 0 <= self.max_sh_degree <= 3:
            raise ConfigError(f"fit.max_sh_degree must be 0..3, got {self.max_sh_degree}")


QUALITY = {
    "draft": dict(iterations=1500, downscale=2, sh_interval=500, normal_from_iter=300,
                  densify=DensifyConfig(start_iter=100, stop_iter=1000, interval=100, reset_interval=0,
                                        max_gaussians=40_000),
                  propagation=PropagationConfig(interval=50, start_iter=200, stop_iter=1000)),
    "default": dict(iterations=7000, downscale=1,
                    densify=DensifyConfig(start_iter=300, stop_iter=4000, interval=150, reset_interval=2000,
                                          max_gaussians=300_000),
                    propagation=PropagationConfig(interval=100, start_iter=500, stop_iter=4000)),
    "high": dict(iterations=12000, downscale=1,
                 densify=DensifyConfig(start_iter=500, stop_iter=8000, interval=150, reset_interval=3000,
                                       max_gaussians=1_000_000),
                 propagation=PropagationConfig(interval=150, start_iter=500, stop_iter=8000)),
}


def quality_config(quality: str, **overrides) -> FitConfig:
    if quality not in QUALITY:
        raise ConfigError(f"unknown fit quality {quality!r}; choose from {', '.join(QUALITY)}")
    return FitConfig(quality=quality, **{**QUALITY[quality], **overrides})


@dataclasses.dataclass
class BlockFit:
    block_id: str
    n_gaussians: int
    n_train: int
    n_test: int
    test: dict
    seconds: float
    origin: list[float]
    status: str = "ok"


@dataclasses.dataclass
class FitResult:
    out: pathlib.Path
    blocks: list[BlockFit]
    scene_test: dict = dataclasses.field(default_factory=dict)   # held-out views of the merged blocks

    def summary(self) -> dict:
        ok = [b for b in self.blocks if b.status == "ok"]
        st = self.scene_test or {}
        return {"blocks": len(self.blocks), "fitted": len(ok), "gaussians": sum(b.n_gaussians for b in ok),
                "test_views": st.get("n_views", 0), "test_psnr_db": st.get("psnr_db"), "test_ssim": st.get("ssim"),
                "seconds": round(sum(b.seconds for b in self.blocks), 1)}


def read_blocks(blocks_json) -> dict:
    path = pathlib.Path(blocks_json)
    if path.is_dir():
        path = path / "blocks.json"
    data = read_json(path)
    if "blocks" not in data or "sfm" not in data:
        raise InputDataError(f"{path}: not a blocks.json (expected keys 'sfm' and 'blocks')")
    data["_path"] = str(path)
    return data


def split_views(names: list[str], holdout_every: int, centres: dict | None = None) -> tuple[list[str], list[str]]:
    """(train, test): one image in ``holdout_every`` held out for evaluation.

    Without ``centres`` every ``holdout_every``-th image by name. With ``centres`` (name -> camera
    centre x, y) the held-out images are spread evenly, in name order, over the images whose centre
    lies inside the convex hull of all centres: a view at the edge of the flight sees ground that
    no other view sees, so scoring it measures extrapolation, not the fit, and training without it
    loses the scene's border. Falls back to the name rule when too few images are inside."""
    names = sorted(names)
    if holdout_every < 2 or len(names) < 2 * holdout_every:
        return names, []
    test = names[holdout_every - 1::holdout_every]
    if centres is not None:
        inner = interior_views(names, centres)
        k = len(test)
        if len(inner) >= 2 * k:
            test = [inner[int((i + 0.5) * len(inner) / k)] for i in range(k)]
    held = set(test)
    return [n for n in names if n not in held], test


def interior_views(names: list[str], centres: dict) -> list[str]:
    """The ``names`` whose camera centre (x, y) lies inside the convex hull of all of them, farther
    than 1 % of the hull's size from its edge (sorted)."""
    import shapely

    pts = {n: centres[n] for n in names if n in centres}
    if len(pts) < 4:
        return []
    hull = shapely.MultiPoint([tuple(map(float, p[:2])) for p in pts.values()]).convex_hull
    if hull.geom_type != "Polygon":
        return []
    x0, y0, x1, y1 = hull.bounds
    tol = 0.01 * max(x1 - x0, y1 - y0)
    edge = hull.exterior
    return sorted(n for n, p in pts.items() if edge.distance(shapely.Point(float(p[0]), float(p[1]))) > tol)


def camera_centres(sfm_dir, model=None) -> dict:
    """Name -> camera centre (x, y, z) of every registered image of the SfM model."""
    import numpy as np

    from gsrecon.sfm.colmap import load_model

    rec, _ = model or load_model(sfm_dir)
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            m = np.asarray(im.cam_from_world().matrix())
            out[im.name] = -m[:, :3].T @ m[:, 3]
    return out


def train(gaussians, views, cfg: FitConfig, extent: float, out, *, resume: bool = True, logger: bool = True,
          progress_bar: bool | None = None, callbacks: list | None = None):
    """Train ``gaussians`` on ``views`` with Lightning; checkpoints in ``out/checkpoints`` (resumed
    from ``last.ckpt`` when ``resume``), TensorBoard in ``out/tb``. Returns the trained module."""
    import torch

    from gsrecon.splat.lightning import SplatModule, pl

    if not views:
        raise InputDataError("training needs at least one view")
    if progress_bar is None:
        progress_bar = os.environ.get("GSRECON_QUIET") != "1"
    # Lightning's start-up lines (GPU/TPU availability, tips) are noise here; warnings still show
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    out = pathlib.Path(out)
    torch.manual_seed(cfg.seed)
    module = SplatModule(gaussians, views, cfg, extent)
    ckpt_dir = out / "checkpoints"
    callbacks = list(callbacks or []) + [pl.callbacks.ModelCheckpoint(dirpath=str(ckpt_dir), filename="step{step}",
                                              every_n_train_steps=cfg.checkpoint_every, save_last=True,
                                              save_top_k=1, auto_insert_metric_name=False)]
    tb = pl.loggers.TensorBoardLogger(str(out), name="tb", version=0) if logger else False
    # the run ends at max_steps; epochs are not a unit here (a resumed run starts a new one)
    trainer = pl.Trainer(max_steps=cfg.iterations, max_epochs=-1, accelerator="cpu", devices=1, logger=tb,
                         callbacks=callbacks, enable_progress_bar=progress_bar, enable_model_summary=False,
                         num_sanity_val_steps=0, log_every_n_steps=10)
    last = ckpt_dir / "last.ckpt"
    ckpt = str(last) if resume and last.exists() else None
    if ckpt:
        log.info("resuming from %s", last)
    with warnings.catch_warnings():
        # the checkpoint holds the state after the iteration's step, which is what resume expects
        warnings.filterwarnings("ignore", message=".*ModelCheckpoint with manual optimization.*")
        warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")
        # batches carry nothing (the view comes from the iteration number), so mid-epoch resume is exact
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before the epoch.*")
        trainer.fit(module, ckpt_path=ckpt)
    return module


def fit_block(block: dict, sfm_dir, out, cfg: FitConfig, *, holdout=(), images_dir=None, resume: bool = True,
              logger: bool = True, progress_bar: bool | None = None) -> BlockFit:
    """Train one block of a partition on its images not in ``holdout`` (those it has are its test
    views); writes ``out/gaussians.ply`` and ``out/metrics.json``."""
    from gsrecon.core.runtime import configure_threads
    from gsrecon.sfm.colmap import load_model
    from gsrecon.splat.gaussians import Gaussians
    from gsrecon.splat.lightning import evaluate_views
    from gsrecon.splat.views import block_points, load_views, local_origin

    configure_threads()
    out = pathlib.Path(out)
    t0 = time.perf_counter()
    box = block["expanded_box"]
    origin = local_origin(block["core_box"])
    holdout = set(holdout)
    train_names = sorted(n for n in block["images"] if n not in holdout)
    test_names = sorted(n for n in block["images"] if n in holdout)
    model = load_model(sfm_dir)
    kw = dict(images_dir=images_dir, downscale=cfg.downscale, origin=origin, model=model)
    train_views = load_views(sfm_dir, train_names, **kw)
    test_views = load_views(sfm_dir, test_names, **kw)
    xyz, rgb = block_points(sfm_dir, block["point_ids"], origin, model=model)
    extent = 0.5 * math.hypot(box[2] - box[0], box[3] - box[1])
    gaussians = Gaussians.from_points(xyz, rgb, max_sh_degree=cfg.max_sh_degree, init_opacity=cfg.init_opacity)
    module = train(gaussians, train_views, cfg, extent, out, resume=resume, logger=logger, progress_bar=progress_bar)
    g = module.gaussians
    metrics = evaluate_views(g, test_views, sh_degree=module.sh_degree(cfg.iterations), tile_size=cfg.tile_size)
    g.to_ply(out / "gaussians.ply", origin=origin)
    seconds = time.perf_counter() - t0
    result = BlockFit(block["id"], len(g), len(train_views), len(test_views), metrics, round(seconds, 2),
                      [float(v) for v in origin])
    write_json(out / "metrics.json", {**dataclasses.asdict(result), "core_box": block["core_box"],
                                      "expanded_box": box, "train_images": train_names, "test_images": test_names,
                                      "config": dataclasses.asdict(cfg)})
    return result


def fit(blocks_json, out, cfg: FitConfig = FitConfig(), *, block_id: str | None = None, images_dir=None,
        resume: bool = True, executor: Literal["local", "ray"] = "local", ray_cfg=None) -> FitResult:
    """Train every usable block (or ``block_id``) of a partition; writes ``out/fit.json``."""
    data = read_blocks(blocks_json)
    sfm_dir = pathlib.Path(data["sfm"])
    blocks = [b for b in data["blocks"] if b.get("status") == "ok"]
    if block_id is not None:
        blocks = [b for b in data["blocks"] if b["id"] == block_id]
        if not blocks:
            raise InputDataError(f"{data['_path']}: no block {block_id!r} (have "
                                 f"{', '.join(b['id'] for b in data['blocks'])})")
        if blocks[0].get("status") != "ok":
            raise InputDataError(f"{data['_path']}: block {block_id} is not usable: {blocks[0]['status']}")
    if not blocks:
        raise InputDataError(f"{data['_path']}: no usable block")
    out = pathlib.Path(out)
    scene_images = sorted({n for b in data["blocks"] for n in b["images"]})
    _, holdout = split_views(scene_images, cfg.holdout_every, camera_centres(sfm_dir))
    if executor == "local":
        results = [fit_block(b, sfm_dir, out / b["id"], cfg, holdout=holdout, images_dir=images_dir, resume=resume)
                   for b in blocks]
    elif executor == "ray":
        from gsrecon.splat.executors import RayConfig, fit_blocks_ray

        results = fit_blocks_ray(blocks, sfm_dir.resolve(), out, cfg, holdout=holdout, resume=resume,
                                 ray_cfg=ray_cfg or RayConfig(),
                                 images_dir=pathlib.Path(images_dir).resolve() if images_dir else None)
    else:
        raise ConfigError(f"unknown executor {executor!r}; choose from local, ray")
    skipped = [BlockFit(b["id"], 0, 0, 0, {}, 0.0, [], status=b["status"])
               for b in data["blocks"] if b.get("status") != "ok" and block_id is None]
    res = FitResult(out, results + skipped)
    by_id = {b["id"]: b for b in data["blocks"]}
    info = {"blocks_json": str(pathlib.Path(data["_path"]).resolve()), "sfm": str(sfm_dir),
            "config": dataclasses.asdict(cfg), "holdout": holdout,
            "blocks": [{**dataclasses.asdict(r), "core_box": by_id[r.block_id]["core_box"],
                        "expanded_box": by_id[r.block_id]["expanded_box"],
                        "gaussians": f"{r.block_id}/gaussians.ply" if r.status == "ok" else None}
                       for r in res.blocks]}
    write_json(out / "fit.json", info)
    # the held-out views rendered from all blocks together (each cropped to its core box)
    if holdout and block_id is None:
        res.scene_test = evaluate_scene(out, holdout, images_dir=images_dir)
    else:
        res.scene_test = {"n_views": 0, "note": "one block fitted" if block_id else "no image held out"}
    write_json(out / "fit.json", {**info, "scene_test": res.scene_test, "summary": res.summary()})
    return res


def evaluate_scene(fit_dir, names: list[str], *, images_dir=None) -> dict:
    """PSNR / SSIM of the merged blocks on the views ``names`` (the scene's held-out images)."""
    from gsrecon.splat.export import merged_gaussians
    from gsrecon.splat.lightning import evaluate_views
    from gsrecon.splat.views import load_views

    from gsrecon.splat.export import read_fit

    info = read_fit(fit_dir)
    cfg = info["config"]
    g, origin = merged_gaussians(info)
    views = load_views(info["sfm"], names, images_dir=images_dir, downscale=cfg["downscale"], origin=origin)
    degree = min(cfg["max_sh_degree"], (cfg["iterations"] - 1) // max(cfg["sh_interval"], 1))
    return evaluate_views(g, views, sh_degree=degree, tile_size=cfg["tile_size"])

