"""The ground stage's configuration, the parameters the rule chose, and the result."""

from __future__ import annotations

import dataclasses

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.geom.classes import check_mode

GROUND = 2   # ASPRS classes written to ground.las


OTHER = 1


LOW_NOISE = 7


LOW_VEGETATION = 3


@dataclasses.dataclass(frozen=True)
class GroundConfig:
    method: str = "csf"                     # csf (the cloth, levelled and re-tested) or hisa (lowest interval)
    classes: str = "auto"                   # the cloud's class 2: auto (when plausible), use, ignore
    hisa_bin_m: float = 2.0                 # hisa: z interval (the paper's 2 m)
    hisa_min_fraction: float = 0.01         # hisa: the lowest interval holding this share of the points is ground
    hisa_tile_m: float = 0.0                # hisa: 0 = one histogram for the whole cloud (the paper's, flat
                                            # sites); > 0 = one per tile this size (terrain with relief)
    # None = chosen from the data by choose_parameters (the default for every cloud)
    cloth_resolution_m: float | None = None
    rigidness: int | None = None            # 1 steep, 2 relief, 3 flat (CSF's scale)
    class_threshold_m: float | None = None
    height_tolerance_m: float | None = None  # t0 of the DTM re-test
    slope_smooth: bool = True               # CSF's slope post-processing
    cloth_detrend: bool = True              # each cloth runs on its points minus their least-squares plane
    cloth_iterations: int = 500
    time_step: float = 0.65
    tile_m: float = 250.0                   # the cloth runs on tiles this size (plus a margin each side:
    tile_margin_m: float = 10.0             # this, and at least 10 cloth cells)
    passes: int = 3                         # levelling passes after the first CSF run; 0 = plain CSF
    pass_change_stop: float = 0.001         # stop levelling once a pass changes fewer points than this share
    level_cell_m: float = 2.0               # DTM used for levelling: cell and smoothing window
    level_smooth_cells: int = 5
    retest: bool = True                     # DTM re-test after every CSF pass
    retest_iterations: int = 10
    retest_window_px: int = 64              # late re-test rounds re-make the DTM on tiles this size around
                                            # what changed (0 = always the whole raster)
    retest_cell_m: float | None = None      # None = max(0.5, min(1, spacing))
    slope_tolerance_above: float = 0.5      # k_above (m per unit slope)
    slope_tolerance_below: float = 2.0      # k_below
    outlier_cell_m: float = 10.0            # low-noise test; outlier_gap_m 0 disables it
    outlier_gap_m: float = 2.0
    outlier_max_fraction: float = 0.1
    dtm_gsd_m: float = 1.0
    dtm_max_gap_m: float = 10.0             # DTM pixels farther than this from any point are nodata
    wall_foot_height_m: float = 2.5         # ground points with a wall standing on them are not ground
    wall_foot_cell_m: float = 0.2           # (geom.ground.walls): points in this share of the height bands of
    wall_foot_fill: float = 0.8             # this size up to this height (the lowest building the buildings
                                            # stage models, candidates.min_height_m) above them, within a cell
                                            # around; height 0 disables it
    last_returns: bool = True               # lidar: a return its pulse has a later return after is not ground
    low_vegetation: bool = True             # coloured clouds: green ground points above the bare ground
    low_veg_window_m: float = 3.0           # (geom.ground.lowveg: the opening of the lowest ground points
    low_veg_min_height_m: float = 0.15      # with this window) by more than max(min height, noise factor x
    low_veg_noise_factor: float = 5.0       # the ground's noise) are low vegetation, class 3
    low_veg_vdvi: float = 0.05              # "green": VDVI above this

    def __post_init__(self):
        check_mode(self.classes, "ground.classes")
        if self.method not in ("csf", "hisa"):
            raise InputDataError(f"ground.method must be 'csf' or 'hisa', got {self.method!r}")
        if not (self.hisa_bin_m > 0 and 0 < self.hisa_min_fraction < 1 and self.hisa_tile_m >= 0):
            raise InputDataError("ground: hisa_bin_m > 0, 0 < hisa_min_fraction < 1 and hisa_tile_m >= 0 needed")
        for name in ("cloth_resolution_m", "class_threshold_m", "height_tolerance_m", "retest_cell_m"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise InputDataError(f"ground.{name} must be positive, got {v}")
        if self.rigidness is not None and self.rigidness not in (1, 2, 3):
            raise InputDataError(f"ground.rigidness must be 1, 2 or 3, got {self.rigidness}")
        if self.retest_window_px < 0 or 0 < self.retest_window_px < 8:
            raise InputDataError("ground.retest_window_px must be 0 (whole raster) or at least 8")
        if self.passes < 0 or self.retest_iterations < 1:
            raise InputDataError("ground.passes must be >= 0 and ground.retest_iterations >= 1")
        if not 0 <= self.pass_change_stop < 1:
            raise InputDataError("ground.pass_change_stop must be in [0, 1)")
        if not (self.tile_m > 0 and self.tile_margin_m > 0):
            raise InputDataError("ground.tile_m and ground.tile_margin_m must be positive")
        if not (self.dtm_gsd_m > 0 and self.level_cell_m > 0 and self.outlier_cell_m > 0):
            raise InputDataError("ground: cell sizes must be positive")
        if not (self.wall_foot_height_m >= 0 and self.wall_foot_cell_m > 0 and 0 < self.wall_foot_fill <= 1):
            raise InputDataError("ground: wall_foot_height_m >= 0, wall_foot_cell_m > 0 and 0 < wall_foot_fill <= 1 "
                                 "needed")
        if not (self.low_veg_window_m > 0 and self.low_veg_min_height_m > 0 and self.low_veg_noise_factor >= 0):
            raise InputDataError("ground: low_veg_window_m > 0, low_veg_min_height_m > 0 and low_veg_noise_factor >= 0 "
                                 "needed")
        if self.wall_foot_height_m > 40 * self.wall_foot_cell_m:
            raise InputDataError(f"ground.wall_foot_height_m {self.wall_foot_height_m} spans more than 40 bands of "
                                 f"wall_foot_cell_m {self.wall_foot_cell_m}")


@dataclasses.dataclass(frozen=True)
class GroundParameters:
    """The parameters actually used, and the statistics they were chosen from."""

    spacing_m: float
    slope_p90: float
    noise_m: float
    cloth_resolution_m: float
    rigidness: int
    class_threshold_m: float
    height_tolerance_m: float
    retest_cell_m: float


@dataclasses.dataclass
class GroundResult:
    ground: np.ndarray          # bool per input point
    low_noise: np.ndarray       # bool per input point (kept off the cloth; never ground)
    dtm: np.ndarray             # [H, W] float64, NaN = nodata
    grid: RasterGrid
    params: GroundParameters
    seconds: dict               # per step, adding up to the filter's time: "cloth" is the time it waited
                                # for the cloth (the first one runs while this process sorts its grids)
    changed: list = dataclasses.field(default_factory=list)   # per step (re-tested cloth, each levelling
                                                               # pass): share of working points re-classified
    wall_feet: int = 0          # points within the re-test's tolerance taken out as wall feet
    not_last: int = 0           # ... and as returns their pulse went on below (last_returns)
    low_vegetation: np.ndarray | None = None   # bool per input point: green points taken out of the ground
    low_vegetation_info: dict = dataclasses.field(default_factory=dict)   # (geom.ground.lowveg), for the report

    @property
    def classification(self) -> np.ndarray:
        """ASPRS classes: 2 ground, 3 low vegetation, 7 low noise, 1 other."""
        other = np.where(self.low_noise, LOW_NOISE, OTHER)
        if self.low_vegetation is not None:
            other = np.where(self.low_vegetation, LOW_VEGETATION, other)
        return np.where(self.ground, GROUND, other).astype(np.uint8)

    def summary(self) -> dict:
        n = len(self.ground)
        return {"points": int(n), "ground": int(self.ground.sum()), "other": int(n - self.ground.sum()),
                "low_noise": int(self.low_noise.sum()), "ground_share": float(self.ground.mean()) if n else 0.0,
                "parameters": dataclasses.asdict(self.params), "seconds": self.seconds,
                "changed_per_step": self.changed, "wall_feet": self.wall_feet, "not_last_returns": self.not_last,
                "low_vegetation": {**self.low_vegetation_info,
                                   "points": int(self.low_vegetation.sum()) if self.low_vegetation is not None else 0},
                "dtm": {**self.grid.to_json(), "valid_pixels": int(np.isfinite(self.dtm).sum()),
                        "z_min": float(np.nanmin(self.dtm)) if np.isfinite(self.dtm).any() else None,
                        "z_max": float(np.nanmax(self.dtm)) if np.isfinite(self.dtm).any() else None}}
