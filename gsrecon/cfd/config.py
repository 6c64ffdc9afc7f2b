"""The cfd stage's settings, and the inflow they make: the log-law atmospheric boundary layer."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import ConfigError

KAPPA = 0.41
CMU = 0.09
NU_AIR = 1.5e-5
CELLS = {"coarse": 1, "base": 0, "fine": -1}     # exponent of the refinement ratio on every mesh length
CANOPIES = {"drag": "kOmegaSST", "lopes-da-costa": "kEpsilonLopesdaCosta"}    # canopy -> RAS model


@dataclasses.dataclass(frozen=True)
class CfdConfig:
    directions_deg: tuple[float, ...] = (270.0,)   # where the wind comes from, clockwise from north
    cells: str = "coarse"                          # coarse | base | fine (lengths x r, x 1, / r)
    refinement_ratio: float = 1.3
    cell_m: float = 0.0                 # background cell of the base mesh; 0: H / 3
    building_cell_m: float = 0.0        # wanted cell at the buildings on the base mesh; 0: H / 6
    first_cell_m: float = 0.0           # first cell above the ground on the base mesh; 0: cell_m / 4
    upwind_h: float = 5.0
    side_h: float = 5.0
    downstream_h: float = 15.0
    height_h: float = 6.0
    max_blockage: float = 0.03
    u_ref_ms: float = 5.0               # reference speed at z_ref_m (the paper's 5 m/s at 10 m)
    z_ref_m: float = 10.0
    z0_m: float = 0.1                   # aerodynamic roughness of the terrain
    iterations: int = 500
    tolerance: float = 1e-4             # residual control (the paper's 1e-6 is for long runs)
    write_every: int = 100              # iterations between written times (a killed run resumes from the last)
    probe_height_m: float = 2.0         # pedestrian level
    monitor_spacing_m: float = 0.0      # monitoring points on a grid in the densified zone; 0: twice the base
                                        # mesh's cell at the buildings
    processes: int = 1                  # MPI ranks of snappyHexMesh and simpleFoam
    terrain: bool = True                # the DTM's relief (when a DTM is given) as the ground; else flat
    terrain_blend_h: float = 2.0        # the relief fades to flat over this many H beyond the densified zone
    trees: bool = True                  # tree crowns (when given) as canopies
    canopy: str = "drag"                # drag: k-omega SST with the momentum sink S_u (eq. 14);
                                        # lopes-da-costa: k-epsilon with S_u, S_k and S_eps (eqs. 14-16)
    tree_drag_cd: float = 0.2           # canopy drag coefficient C_d
    leaf_area_density: float = 1.0      # a, m2 of leaves per m3 of crown
    canopy_beta_p: float = 1.0          # eqs. 15-16's constants (Sanz 2003; Katul et al. 2004)
    canopy_beta_d: float = 5.03
    canopy_c_eps: float = 0.78

    def __post_init__(self):
        if self.cells not in CELLS:
            raise ConfigError(f"cfd.cells must be one of {', '.join(CELLS)}, got {self.cells!r}")
        if not self.directions_deg:
            raise ConfigError("cfd.directions_deg needs at least one direction")
        if self.refinement_ratio <= 1 or self.u_ref_ms <= 0 or self.z0_m <= 0 or self.z_ref_m <= 0:
            raise ConfigError("cfd: refinement_ratio > 1, u_ref_ms > 0, z0_m > 0, z_ref_m > 0 required")
        if min(self.upwind_h, self.side_h, self.downstream_h, self.height_h) <= 0:
            raise ConfigError("cfd: the domain's upwind_h, side_h, downstream_h and height_h must be > 0")
        if self.iterations < 1 or self.write_every < 1 or self.processes < 1:
            raise ConfigError("cfd: iterations, write_every and processes must be >= 1")
        if min(self.cell_m, self.building_cell_m, self.first_cell_m, self.monitor_spacing_m) < 0:
            raise ConfigError("cfd: cell sizes and the monitor spacing must be >= 0 (0: from H)")
        if self.canopy not in CANOPIES:
            raise ConfigError(f"cfd.canopy must be one of {', '.join(CANOPIES)}, got {self.canopy!r}")
        if not 0 < self.terrain_blend_h < min(self.upwind_h, self.side_h, self.downstream_h):
            raise ConfigError("cfd.terrain_blend_h must be > 0 and below upwind_h, side_h and downstream_h "
                              "(the relief fades to flat inside the domain)")

    @property
    def turbulence_model(self) -> str:
        return CANOPIES[self.canopy]


def friction_velocity(cfg: CfdConfig) -> float:
    return KAPPA * cfg.u_ref_ms / math.log((cfg.z_ref_m + cfg.z0_m) / cfg.z0_m)


def log_law(z, cfg: CfdConfig):
    """The inflow's speed at heights ``z`` above the ground (m/s)."""
    return friction_velocity(cfg) / KAPPA * np.log((np.asarray(z, float) + cfg.z0_m) / cfg.z0_m)
