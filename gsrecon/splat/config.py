"""The fit's configuration: :class:`FitConfig` and its quality presets (``draft``, ``default``, ``high``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from gsrecon.core.errors import ConfigError
from gsrecon.splat.propagation import PropagationConfig
from gsrecon.splat.strategy import DensifyConfig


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
