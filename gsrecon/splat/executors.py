"""Executors of per-block training: blocks as Ray tasks on a local or remote Ray cluster.

The task body is :func:`gsrecon.splat.block.fit_block`, the very function the in-process executor
calls, so both give the same outputs for the same seed. A task that dies with its worker (node
lost, out of memory) is retried ``max_retries`` times and resumes from the block's last
checkpoint; an exception raised by the block itself (bad input) is not retried.
"""

from __future__ import annotations

import logging
import os
import pathlib

from gsrecon.core.parallel import ray_session
from gsrecon.splat.block import fit_block
from gsrecon.splat.config import RayConfig

log = logging.getLogger(__name__)


def fit_blocks_ray(blocks: list[dict], sfm_dir, out, cfg, *, holdout=(), images_dir=None, resume: bool = True,
                   ray_cfg: RayConfig = RayConfig()) -> list:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - ray is a dependency
        raise RuntimeError("--executor ray needs the 'ray' package (pip install ray)") from e

    with ray_session(ray_cfg.address, max(ray_cfg.cpus_per_task, os.cpu_count() or 1)):
        return _fit_on_ray(ray, blocks, sfm_dir, out, cfg, holdout, images_dir, resume, ray_cfg)


def _fit_on_ray(ray, blocks, sfm_dir, out, cfg, holdout, images_dir, resume, ray_cfg: RayConfig) -> list:
    out = pathlib.Path(out).resolve()
    env = {"GSRECON_NUM_THREADS": str(ray_cfg.cpus_per_task), "GSRECON_QUIET": "1"}

    @ray.remote(num_cpus=ray_cfg.cpus_per_task, num_gpus=ray_cfg.gpus_per_task, max_retries=ray_cfg.max_retries,
                retry_exceptions=False, runtime_env={"env_vars": env})
    def _task(block):
        return fit_block(block, sfm_dir, out / block["id"], cfg, holdout=holdout, images_dir=images_dir,
                         resume=resume, progress_bar=False)

    refs = [_task.remote(b) for b in blocks]
    log.info("submitted %d blocks to Ray (%s)", len(refs), ray_cfg.address or "local instance")
    return ray.get(refs)
