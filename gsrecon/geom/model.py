"""What every roof modeller returns for one building (:class:`RoofModel`), the checked solid over a roof
partition, and the residual measures the modellers and the model choice share."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.cityjson import BuildingSolid, check_solid
from gsrecon.geom.footprint import solid_from_mesh
from gsrecon.geom.roofmesh import LowRoofPlane, partition_mesh

RESIDUAL_CAP_M = 1.0   # residuals are capped here when models are compared: a step put 0.1 m off leaves a
                       # sliver of points 3 m off, which would dominate although the model is right


def capped_fit(residual: np.ndarray, over: np.ndarray) -> float:
    """Mean |residual| capped at :data:`RESIDUAL_CAP_M` over the points ``over`` the model."""
    return float(np.mean(np.minimum(np.abs(residual[over]), RESIDUAL_CAP_M)))


def rmse(residual: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sqrt(np.mean(residual[mask] ** 2)))


@dataclasses.dataclass
class RoofModel:
    """A LoD2.2 attempt for one building: the solid (None when it failed), why, and what it stands on."""

    solid: BuildingSolid | None
    note: str
    rmse_m: float | None = None
    partition: object | None = None              # geom.roofs.RoofPartition
    planes: list = dataclasses.field(default_factory=list)   # (normal, d) of the planes it was built from
    fit_m: float | None = None                   # mean min(|z - model|, 1 m) over every point over the model
    mesh: tuple | None = None                    # (vertices, triangles) of the solid
    residual: np.ndarray | None = None           # z - model roof per point (NaN off the model)
    chimneys: int = 0
    checked: bool = False                        # the solid passed check_solid (no need to ask again)
    vegetation: bool = False                     # no solid because the points are a crown's, not a roof's
    footprint: object | None = None              # the outline it stands on where not the one given (crowns cut off)


class Checked(NamedTuple):
    solid: BuildingSolid | None
    mesh: tuple | None
    why: str                    # "" when valid
    low_plane: int | None       # the plane that came within min_height_m of the base, when that was why


def checked_solid(bid: str, part, planes: list, z_base: float, lod: str = "2.2",
                  min_height_m: float = 0.5) -> Checked:
    """The solid over a roof partition, checked: (solid, mesh, "", None) or (None, None, why not, the plane
    that came too near the base or None). The mesh is made over the partition's regions, and where that
    solid fails its check, over its cells (:func:`~gsrecon.geom.roofmesh.partition_mesh`, ``by_cells``):
    a region's outline can carry a sliver the cells do not (a cell under 1e-6 m² left out of the
    arrangement leaves a slit between two of them, which the cells' vertices, merged within 1 mm, close)."""
    out = _checked(bid, part, planes, z_base, lod, min_height_m, by_cells=False)
    if out.solid is None and out.low_plane is None:
        return _checked(bid, part, planes, z_base, lod, min_height_m, by_cells=True)
    return out


def _checked(bid, part, planes, z_base, lod, min_height_m, by_cells: bool) -> Checked:
    try:
        mesh = partition_mesh(part, planes, z_base, min_height_m, by_cells=by_cells)
        solid = solid_from_mesh(bid, *mesh, lod=lod)
    except LowRoofPlane as e:
        return Checked(None, None, f"did not make a solid ({e})", e.plane)
    except (InputDataError, ValueError) as e:
        return Checked(None, None, f"did not make a solid ({e})", None)
    problems = check_solid(solid)
    if problems:
        return Checked(None, None, f"did not make a valid solid ({'; '.join(problems)})", None)
    return Checked(solid, mesh, "", None)
