"""One block's fit: its views split into training and held-out ones, the Lightning training with
checkpoints and TensorBoard, and the block's outputs (``gaussians.ply``, ``metrics.json``). The local
and the Ray executor both run :func:`fit_block`."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import pathlib
import time
import warnings

import shapely
import torch

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import write_json
from gsrecon.core.runtime import configure_threads
from gsrecon.sfm.colmap import load_model
from gsrecon.splat.config import FitConfig
from gsrecon.splat.device import resolve_device, trainer_device
from gsrecon.splat.gaussians import Gaussians
from gsrecon.splat.lightning import LOG_EVERY, SplatModule, evaluate_views, pl
from gsrecon.splat.views import block_points, load_views, local_origin

log = logging.getLogger(__name__)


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


def train(gaussians, views, cfg: FitConfig, extent: float, out, *, resume: bool = True, logger: bool = True,
          progress_bar: bool | None = None, callbacks: list | None = None):
    """Train ``gaussians`` on ``views`` with Lightning; checkpoints in ``out/checkpoints`` (resumed
    from ``last.ckpt`` when ``resume``), TensorBoard in ``out/tb``. Returns the trained module."""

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
    device = resolve_device(cfg.device)
    log.info("fitting on %s", device)
    trainer = pl.Trainer(max_steps=cfg.iterations, max_epochs=-1, **trainer_device(device), logger=tb,
                         callbacks=callbacks, enable_progress_bar=progress_bar, enable_model_summary=False,
                         num_sanity_val_steps=0, log_every_n_steps=LOG_EVERY)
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
    g = module.gaussians.to(resolve_device(cfg.device))   # the trainer hands the module back on the CPU
    metrics = evaluate_views(g, test_views, sh_degree=module.sh_degree(cfg.iterations), tile_size=cfg.tile_size)
    g.cpu().to_ply(out / "gaussians.ply", origin=origin)
    seconds = time.perf_counter() - t0
    result = BlockFit(block["id"], len(g), len(train_views), len(test_views), metrics, round(seconds, 2),
                      [float(v) for v in origin])
    write_json(out / "metrics.json", {**dataclasses.asdict(result), "core_box": block["core_box"],
                                      "expanded_box": box, "train_images": train_names, "test_images": test_names,
                                      "config": dataclasses.asdict(cfg)})
    return result
