"""Configuration of the synthetic UAV town and its presets (``tiny``, ``demo``, ``large``)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from gsrecon.core.errors import ConfigError

ROOF_TYPES = ("flat", "gable", "hip", "shed", "pyramid", "mansard", "stepped")
FOOTPRINTS = ("rect", "L", "T", "U")


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic town. Same config + same ``seed`` = same files."""

    preset: Literal["tiny", "demo", "large", "custom"] = "demo"
    seed: int = 0
    # layout: a grid of lots separated by roads
    lots_x: int = 3
    lots_y: int = 3
    lot_size_m: float = 22.0
    road_width_m: float = 7.0
    setback_m: float = 2.0
    park_lots: int = 0                    # lots with trees and no building
    terrain_slope: tuple[float, float] = (0.02, 0.01)   # dz/dx, dz/dy
    terrain_relief_m: float = 0.6        # amplitude of smooth terrain noise
    terrain_spacing_m: float = 1.5
    terrain_terrace_m: float = 0.0       # height of terrace steps along x (0 = none)
    terrain_terrace_width_m: float = 30.0  # x period of the terraces; each riser takes 1/5 of it
    trees_per_lot: float = 1.5
    overhang_fraction: float = 0.5       # share of trees placed so that the crown overhangs a roof
    cars_per_road: float = 2.0
    shrubs_per_lot: float = 0.0           # low vegetation on the lawns: bushes 0.3-1.5 m tall (Poisson mean)
    hedge_fraction: float = 0.0           # share of the lots with a hedge along one of their edges
    hedge_height_m: tuple[float, float] = (0.8, 1.8)   # its height, drawn uniformly in this range
    green_roof_fraction: float = 0.3     # of flat/shed/stepped roofs
    chimney_fraction: float = 0.5        # of sloped roofs
    dormer_fraction: float = 0.4         # of gable roofs
    # UAV camera and flight
    image_width_px: int = 640
    image_height_px: int = 480
    focal_px: float = 560.0
    altitude_m: float = 55.0             # above the mean terrain height
    forward_overlap: float = 0.8
    side_overlap: float = 0.75
    flight_coverage: float = 0.85        # share of the town extent the flight lines span
    oblique_count: int = 8
    oblique_tilt_deg: float = 35.0
    gps_sigma_m: float = 0.5             # horizontal GPS noise (1 sigma)
    gps_sigma_z_m: float = 1.0
    # ground control: surveyed targets at road crossings, marked in the photographs (gcp_list.txt)
    gcp_count: int = 5                   # 0 = none
    gcp_sigma_m: float = 0.02            # survey noise (RTK GNSS), horizontal
    gcp_sigma_z_m: float = 0.03
    gcp_click_sigma_px: float = 0.5      # how precisely a target is marked in an image
    supersample: int = 2
    jpeg_quality: int = 92
    image_noise: float = 1.5             # sensor noise, in 8-bit grey levels (1 sigma)
    sun_azimuth_deg: float = 135.0       # clockwise from north
    sun_elevation_deg: float = 50.0
    # true orthophoto and DSM
    ortho_gsd_m: float = 0.1
    # airborne lidar
    als_density_per_m2: float = 12.0
    als_altitude_m: float = 300.0
    als_max_scan_deg: float = 20.0
    als_range_noise_m: float = 0.03
    als_penetration: float = 0.4         # share of pulses on tree crowns that also return from below
    als_crown_depth_m: float = 0.6       # a crown is a volume: first returns from leaves up to this deep in it
    als_noise_fraction: float = 0.0005   # isolated low/high outliers
    # terrestrial lidar
    tls_angular_step_deg: float = 0.5
    tls_max_range_m: float = 60.0
    tls_range_noise_m: float = 0.005
    tls_height_m: float = 1.6
    # ground-truth surface samples
    surface_spacing_m: float = 0.12

    def __post_init__(self):
        positive = ["lot_size_m", "road_width_m", "focal_px", "altitude_m", "ortho_gsd_m",
                    "als_density_per_m2", "tls_angular_step_deg", "surface_spacing_m", "terrain_spacing_m",
                    "terrain_terrace_width_m"]
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"synth.{name} must be > 0, got {getattr(self, name)}")
        if self.gcp_count < 0 or self.gcp_sigma_m < 0 or self.gcp_sigma_z_m < 0 or self.gcp_click_sigma_px < 0:
            raise ConfigError("synth.gcp_count and the gcp noise levels must be >= 0")
        if self.shrubs_per_lot < 0 or not 0 <= self.hedge_fraction <= 1:
            raise ConfigError("synth.shrubs_per_lot must be >= 0 and synth.hedge_fraction in [0, 1]")
        if not 0 < self.hedge_height_m[0] <= self.hedge_height_m[1]:
            raise ConfigError(f"synth.hedge_height_m must be (low, high) with 0 < low <= high, got {self.hedge_height_m}")
        if self.terrain_terrace_m < 0:
            raise ConfigError(f"synth.terrain_terrace_m must be >= 0, got {self.terrain_terrace_m}")
        if self.als_crown_depth_m < 0 or not 0 <= self.als_penetration <= 1:
            raise ConfigError("synth.als_crown_depth_m must be >= 0 and synth.als_penetration in [0, 1]")
        for name in ("lots_x", "lots_y", "image_width_px", "image_height_px", "supersample"):
            if getattr(self, name) < 1:
                raise ConfigError(f"synth.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("forward_overlap", "side_overlap"):
            if not 0.0 <= getattr(self, name) < 0.98:
                raise ConfigError(f"synth.{name} must be in [0, 0.98), got {getattr(self, name)}")
        if self.lot_size_m - 2 * self.setback_m < 8:
            raise ConfigError("synth.lot_size_m - 2*setback_m must be at least 8 m to hold a building")
        if self.park_lots >= self.lots_x * self.lots_y:
            raise ConfigError("synth.park_lots must leave at least one lot for a building")

    @property
    def extent_m(self) -> tuple[float, float]:
        """Size (x, y) of the town: lots and the roads around them."""
        return (self.lots_x * self.lot_size_m + (self.lots_x + 1) * self.road_width_m,
                self.lots_y * self.lot_size_m + (self.lots_y + 1) * self.road_width_m)


PRESETS: dict[str, dict] = {
    # seconds: unit tests
    "tiny": dict(preset="tiny", lots_x=2, lots_y=2, lot_size_m=17.0, road_width_m=6.0, setback_m=1.5,
                 image_width_px=384, image_height_px=288, focal_px=330.0, altitude_m=50.0, flight_coverage=0.6,
                 oblique_count=4, trees_per_lot=1.5, cars_per_road=1.0, ortho_gsd_m=0.15,
                 als_density_per_m2=8.0, tls_angular_step_deg=1.2, surface_spacing_m=0.2,
                 terrain_spacing_m=2.0),
    # a few minutes of pipeline on 2 cores
    "demo": dict(preset="demo", forward_overlap=0.75, tls_angular_step_deg=0.7, shrubs_per_lot=2.0,
                 hedge_fraction=0.5),
    "large": dict(preset="large", lots_x=6, lots_y=6, park_lots=3, altitude_m=70.0, focal_px=600.0,
                  image_width_px=800, image_height_px=600, oblique_count=16, tls_angular_step_deg=0.6,
                  surface_spacing_m=0.15),
}


def preset(name: str, **overrides) -> SynthConfig:
    """The named preset with ``overrides`` applied."""
    if name not in PRESETS:
        raise ConfigError(f"unknown synth preset {name!r}; choose from {', '.join(PRESETS)}")
    return SynthConfig(**{**PRESETS[name], **overrides})
