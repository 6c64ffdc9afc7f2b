"""Ground-filter errors against reference classes (Sithole & Vosselman 2004), and against a labelled truth
surface for a cloud without classes (the images-only dense cloud of a synthetic town)."""

from __future__ import annotations

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.runtime import num_threads


def filter_errors(pred_ground: np.ndarray, ref_ground: np.ndarray) -> dict:
    """Sithole & Vosselman (2004): type I (ground rejected), type II (object accepted), total, kappa."""
    p = np.asarray(pred_ground, dtype=bool)
    r = np.asarray(ref_ground, dtype=bool)
    if p.shape != r.shape:
        raise InputDataError(f"classification lengths differ: {p.shape} vs {r.shape}")
    a = float(np.sum(r & p))     # ground kept
    b = float(np.sum(r & ~p))    # type I
    c = float(np.sum(~r & p))    # type II
    d = float(np.sum(~r & ~p))
    n = a + b + c + d
    po = (a + d) / n
    pe = ((a + b) * (a + c) + (c + d) * (b + d)) / n ** 2
    return {"type1": b / (a + b) if a + b else 0.0, "type2": c / (c + d) if c + d else 0.0,
            "total": (b + c) / n, "kappa": (po - pe) / (1 - pe) if pe < 1 else 1.0, "points": int(n)}


def surface_ground_errors(xyz: np.ndarray, pred_ground: np.ndarray, surface_xyz: np.ndarray,
                          surface_semantic: np.ndarray, max_distance_m: float = 0.5) -> dict:
    """The ground filter of a cloud without classes, scored against a labelled truth surface: every point
    takes the class of its nearest surface sample within ``max_distance_m`` (terrain: ground; roofs, walls,
    trees, shrubs and hedges, cars: objects); points farther from the surface (floaters, noise) are left out
    and counted.

    ``surface_semantic``: the synthetic town's codes (:mod:`gsrecon.synth.scene`, ``gt/surface_all.ply``).
    Returns :func:`filter_errors` on the labelled points, ``labelled`` (their share of the cloud),
    ``building_as_ground`` (the share of the points on roofs and walls that the filter took as ground) and
    those points' counts, ``roof_as_ground`` and ``wall_as_ground``, and ``shrub_as_ground`` (the share of the
    points on shrubs and hedges taken as ground) with ``shrub_points``."""
    from scipy.spatial import cKDTree

    from gsrecon.synth.scene import ROOF, SHRUB, TERRAIN, WALL

    xyz, pred = np.asarray(xyz, dtype=np.float64), np.asarray(pred_ground, dtype=bool)
    if len(pred) != len(xyz):
        raise InputDataError(f"{len(pred)} ground flags for {len(xyz)} points")
    if len(surface_xyz) == 0 or len(surface_xyz) != len(surface_semantic):
        raise InputDataError("the truth surface needs one semantic code per sample, and samples")
    d, j = cKDTree(surface_xyz).query(xyz, distance_upper_bound=max_distance_m, workers=num_threads())
    on = np.isfinite(d)
    if not on.any():
        raise InputDataError(f"no point lies within {max_distance_m} m of the truth surface (another frame?)")
    sem, p = np.asarray(surface_semantic)[j[on]], pred[on]
    e = filter_errors(p, sem == TERRAIN)
    building = np.isin(sem, [ROOF, WALL])
    e.update(labelled=float(on.mean()), max_distance_m=max_distance_m,
             building_as_ground=float(p[building].mean()) if building.any() else 0.0,
             building_points=int(building.sum()), roof_as_ground=int((p & (sem == ROOF)).sum()),
             wall_as_ground=int((p & (sem == WALL)).sum()),
             shrub_as_ground=float(p[sem == SHRUB].mean()) if (sem == SHRUB).any() else 0.0,
             shrub_points=int((sem == SHRUB).sum()))
    return e
