"""The segment stage's configuration, free of torch and ONNX Runtime (the stage table reads it)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from gsrecon.core.errors import ConfigError


TILE_RANGE_PX = (256, 512)   # the tile sizes gsrecon.seg.infer.choose_tiling picks from (model pixels)


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    tile_px: int | None = None   # model pixels; None: per image, the size in 256-512 px that tiles it with the
                                 # fewest pixels (gsrecon.seg.infer.choose_tiling)
    overlap_px: int = 32    # model pixels; 16 is 25 % faster, but Dice on the demo's rendered orthophoto drops 0.707 -> 0.648
    batch_size: int | None = None   # tiles per ONNX Runtime call; None: about 2^18 pixels, at least 2
    threshold: float = 0.5
    output: Literal["mask", "probability"] = "mask"
    bands: tuple[int, ...] | None = None    # 1-based bands of the orthophoto to read as R, G, B
    rescale: Literal["auto", "never"] = "auto"  # auto: an orthophoto of more than 8 bits (uint16, float) is read
                                              # by its own levels (0.5-99.5 % per band); never: refused


    def __post_init__(self):
        if self.overlap_px < 0:
            raise ConfigError(f"segment.overlap_px must be >= 0, got {self.overlap_px}")
        if self.tile_px is not None and self.tile_px <= self.overlap_px:
            raise ConfigError(f"segment.tile_px {self.tile_px} must exceed overlap_px {self.overlap_px}")
        if self.tile_px is None and self.overlap_px >= TILE_RANGE_PX[1]:
            raise ConfigError(f"segment.overlap_px {self.overlap_px} leaves no tile size to choose (they go up to "
                              f"{TILE_RANGE_PX[1]} px): lower it or set tile_px")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"segment.batch_size must be >= 1, got {self.batch_size}")
        if self.rescale not in ("auto", "never"):
            raise ConfigError(f"segment.rescale {self.rescale!r}: choose auto or never")
