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
import pathlib
from typing import Literal

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.io.atomic import write_json
from gsrecon.core.parallel import ParallelConfig, map_ordered
from gsrecon.splat.artifacts import camera_centres, merged_gaussians, read_blocks, read_fit
from gsrecon.splat.block import BlockFit, fit_block, split_views
from gsrecon.splat.config import FitConfig, RayConfig
from gsrecon.splat.executors import fit_blocks_ray
from gsrecon.splat.lightning import evaluate_views
from gsrecon.splat.sh import sh_degree_at
from gsrecon.splat.views import load_views

log = logging.getLogger(__name__)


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
        results = fit_blocks_local(blocks, sfm_dir, out, cfg, holdout=holdout, images_dir=images_dir, resume=resume)
    elif executor == "ray":
        ray_cfg = ray_cfg or RayConfig()
        _check_ray_device(cfg.device, ray_cfg)
        results = fit_blocks_ray(blocks, sfm_dir.resolve(), out, cfg, holdout=holdout, resume=resume,
                                 ray_cfg=ray_cfg,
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


def _fit_task(task: tuple) -> BlockFit:
    block, sfm_dir, out, cfg, holdout, images_dir, resume = task
    return fit_block(block, sfm_dir, out, cfg, holdout=holdout, images_dir=images_dir, resume=resume,
                     progress_bar=False)


def fit_blocks_local(blocks: list[dict], sfm_dir, out, cfg: FitConfig, *, holdout=(), images_dir=None,
                     resume: bool = True) -> list[BlockFit]:
    """The blocks one after another in this process (``cfg.workers`` 1), or ``cfg.workers`` at a time in
    spawned worker processes with ``GSRECON_NUM_THREADS // workers`` threads each
    (:func:`gsrecon.core.parallel.map_ordered`). On a few CPU cores, blocks side by side use them better than
    one block's threads do (docs/fit.md). The results come back in block order; a block's numbers depend
    on its thread count only in the last bits of float sums."""
    out = pathlib.Path(out)
    workers = min(cfg.workers, len(blocks))
    if workers <= 1:
        return [fit_block(b, sfm_dir, out / b["id"], cfg, holdout=holdout, images_dir=images_dir, resume=resume)
                for b in blocks]
    tasks = [(b, sfm_dir, out / b["id"], cfg, tuple(holdout), images_dir, resume) for b in blocks]
    return map_ordered(_fit_task, tasks, ParallelConfig(workers=workers, chunk=1), desc="fitting blocks",
                       unit="block")


def _check_ray_device(device: str, ray_cfg: RayConfig) -> None:
    """A Ray task sees the GPUs it reserves and no others."""
    d = (device or "auto").lower()
    if d.startswith("cuda") and ray_cfg.gpus_per_task <= 0:
        raise ConfigError(f"fit.device {device!r} on Ray needs GPUs reserved per task (--ray-gpus, "
                          "RayConfig.gpus_per_task > 0): a task sees only the GPUs it reserves")
    if d == "cpu" and ray_cfg.gpus_per_task > 0:
        log.warning("each Ray task reserves %.2g GPU but fit.device is cpu: the GPUs stay idle",
                    ray_cfg.gpus_per_task)


def evaluate_scene(fit_dir, names: list[str], *, images_dir=None) -> dict:
    """PSNR / SSIM of the merged blocks on the views ``names`` (the scene's held-out images)."""
    info = read_fit(fit_dir)
    cfg = info["config"]
    g, origin = merged_gaussians(info)
    views = load_views(info["sfm"], names, images_dir=images_dir, downscale=cfg["downscale"], origin=origin)
    degree = sh_degree_at(cfg["iterations"], cfg["max_sh_degree"], cfg["sh_interval"])
    return evaluate_views(g, views, sh_degree=degree, tile_size=cfg["tile_size"],
                          save_dir=pathlib.Path(fit_dir) / "test_views")
