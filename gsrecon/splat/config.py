"""The splatting stages' configuration, free of torch so that the stage table and the command line read it
at no cost: the fit's :class:`FitConfig` (with :class:`DensifyConfig` and :class:`PropagationConfig`) and its
quality presets (``draft``, ``default``, ``high``), the export's :class:`ExportConfig` and :class:`OrthoConfig`,
and the Ray executor's :class:`RayConfig`."""

from __future__ import annotations

import dataclasses
from typing import Literal

from gsrecon.core.errors import ConfigError

DEVICES = "auto, cpu, cuda or cuda:N"     # what a config's ``device`` may name (gsrecon.splat.device)


@dataclasses.dataclass(frozen=True)
class DensifyConfig:
    start_iter: int = 100
    stop_iter: int = 1500
    interval: int = 100               # densify every this many iterations (the paper: 150)
    grad_threshold: float = 0.0002    # mean NDC gradient that triggers clone/split
    clone_scale_ratio: float = 0.01   # clone when the largest scale <= this x scene extent, else split
    split_factor: float = 1.6         # split children have scales / this
    prune_opacity: float = 0.005
    prune_scale_ratio: float = 0.1    # prune Gaussians larger than this x scene extent
    reset_interval: int = 1000        # opacity reset every this many iterations (0 = never)
    reset_opacity: float = 0.01
    max_gaussians: int = 300_000      # never grow beyond this many

    def __post_init__(self):
        if self.interval < 1 or self.start_iter < 0 or self.stop_iter < self.start_iter:
            raise ConfigError("densify: interval >= 1 and 0 <= start_iter <= stop_iter required")
        if self.grad_threshold <= 0 or not 0 < self.prune_opacity < 1:
            raise ConfigError("densify: grad_threshold > 0 and 0 < prune_opacity < 1 required")



# which pixels the propagation searches: every one, or those that min_consistent source views see at the start
SEARCHES = ("all", "seen")


@dataclasses.dataclass(frozen=True)
class PropagationConfig:
    interval: int = 0                 # propagate every this many iterations (0 = off)
    start_iter: int = 300
    stop_iter: int = 1200
    n_sources: int = 3                # nearest views by camera centre used for scoring
    passes: int = 3                   # red-black passes
    patch_radius_px: int = 3          # patch (2r+1)^2 sampled with stride 2
    far_px: int = 5
    n_random: int = 2                 # random perturbations per pixel and pass
    search: str = "all"               # "seen": only pixels that min_consistent sources see at the start
    perturb_normal_deg: float = 10.0
    perturb_depth_ratio: float = 0.02
    ncc_min: float = 0.6
    min_consistent: int = 2
    cost_sources: int = 0             # a plane's cost: 1 - mean NCC of its best this many sources (0: all)
    rel_depth_threshold: float = 0.02
    max_new: int = 4000               # new Gaussians per propagation
    new_opacity: float = 0.3

    def __post_init__(self):
        if self.interval < 0 or self.passes < 1 or self.n_sources < 1:
            raise ConfigError("propagation: interval >= 0, passes >= 1, n_sources >= 1 required")
        if self.search not in SEARCHES:
            raise ConfigError(f"propagation.search must be one of {', '.join(SEARCHES)}, got {self.search!r}")
        if self.min_consistent > self.n_sources:
            raise ConfigError("propagation.min_consistent cannot exceed n_sources")
        if not 0 <= self.cost_sources <= self.n_sources:
            raise ConfigError(f"propagation.cost_sources must be in 0..n_sources ({self.n_sources}), got "
                              f"{self.cost_sources}")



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
    tile_size: int | None = None       # rasterizer tile edge (px); None: chosen per render (choose_tile_size)
    checkpoint_every: int = 500
    log_images_every: int = 500        # TensorBoard image pairs, depth and normal (0 = never)
    seed: int = 0
    device: str = "auto"               # auto (a CUDA GPU if torch sees one), cpu, cuda or cuda:N
    workers: int = 1                   # blocks fitted at once, in worker processes (1: in this process)

    def __post_init__(self):
        if self.iterations < 1 or self.downscale < 1:
            raise ConfigError("fit: iterations >= 1 and downscale >= 1 required")
        if self.workers < 1:
            raise ConfigError(f"fit.workers must be at least 1, got {self.workers}")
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


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    source: Literal["depth", "centres"] = "depth"
    # centres
    min_opacity: float = 0.5
    max_scale_m: float = 1.0          # largest axis of a kept Gaussian
    disc_samples: int = 0             # extra points per kept Gaussian on its disc
    # depth
    n_neighbours: int = 4             # views a depth point is checked in
    min_views: int = 1                # ... and must agree with in at least this many
    consistency_rel: float = 0.01     # relative depth agreement
    pixel_stride: int = 1             # back-project every n-th pixel (per axis)
    downscale: int = 0                # depth maps from the images down-sampled so; 0 = auto: twice the
                                      # training resolution (half its down-sampling), at most full
    passes: int = 3                   # red-black propagation passes per depth map
    n_sources: int = 4                # views each depth map's planes are scored against (propagation.n_sources)
    min_consistent: int = 2           # ... of which this many must confirm a pixel (propagation.min_consistent)
    search: str = "seen"              # propagation.search of the depth maps ("all": every pixel)
    sources: Literal["nearest", "covering"] = "covering"  # the n_sources (and n_neighbours) views of each
                                      # depth map: those that see its rendered surface min_consistent (and
                                      # min_views) times over (gsrecon.splat.propagation.covering_sources), or
                                      # the nearest camera centres
    cost_sources: int = 2             # a plane's cost from its best this many sources (propagation.cost_sources;
                                      # 0: the mean over all)
    crop: bool = True                 # keep each block's core box only
    crop_margin_m: float | None = 2.0  # crop: propagate only where the rendered surface lies within this of
                                      # the box, or nothing was rendered (None: everywhere)
    seed: int = 0
    device: str = "auto"              # where the depth maps are rendered and propagated (gsrecon.splat.device)
    workers: int = 1                  # depth: blocks exported at once, in worker processes (1: in this process)

    def __post_init__(self):
        if not 0 <= self.min_opacity < 1 or self.max_scale_m <= 0 or self.disc_samples < 0:
            raise ConfigError("export: 0 <= min_opacity < 1, max_scale_m > 0, disc_samples >= 0 required")
        if self.source not in ("depth", "centres"):
            raise ConfigError(f"export.source must be depth or centres, got {self.source!r}")
        if self.min_views > self.n_neighbours or self.pixel_stride < 1 or self.consistency_rel <= 0:
            raise ConfigError("export: min_views <= n_neighbours, pixel_stride >= 1, consistency_rel > 0 required")
        if self.search not in SEARCHES:
            raise ConfigError(f"export.search must be one of {', '.join(SEARCHES)}, got {self.search!r}")
        if self.crop_margin_m is not None and self.crop_margin_m < 0:
            raise ConfigError(f"export.crop_margin_m must be >= 0 or null, got {self.crop_margin_m}")
        if self.workers < 1:
            raise ConfigError(f"export.workers must be at least 1, got {self.workers}")
        if self.sources not in ("nearest", "covering"):
            raise ConfigError(f"export.sources must be nearest or covering, got {self.sources!r}")
        if not 1 <= self.min_consistent <= self.n_sources:
            raise ConfigError(f"export.min_consistent must be in 1..n_sources ({self.n_sources}), got "
                              f"{self.min_consistent}")
        if not 0 <= self.cost_sources <= self.n_sources:
            raise ConfigError(f"export.cost_sources must be in 0..n_sources ({self.n_sources}), got {self.cost_sources}")
        if self.downscale < 0 or self.passes < 1:
            raise ConfigError(f"export: downscale >= 0 (0 = auto) and passes >= 1 required, got "
                              f"{self.downscale}, {self.passes}")



@dataclasses.dataclass(frozen=True)
class OrthoConfig:
    gsd_m: float = 0.1
    min_alpha: float = 0.5
    tile_px: int = 512
    tile_size: int | None = None      # None: chosen per tile of the orthophoto (choose_tile_size)

    def __post_init__(self):
        if self.gsd_m <= 0 or self.tile_px < 16 or not 0 < self.min_alpha <= 1:
            raise ConfigError("ortho: gsd_m > 0, tile_px >= 16, 0 < min_alpha <= 1 required")



@dataclasses.dataclass(frozen=True)
class RayConfig:
    address: str | None = None       # None: start a local instance; "auto" or "ray://host:port": join a cluster
    cpus_per_task: int = 1
    gpus_per_task: float = 0.0
    max_retries: int = 2

