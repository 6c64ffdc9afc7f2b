"""Generators and stand-ins shared by the test modules."""

from __future__ import annotations

import os
import pathlib
import shutil

import numpy as np

from gsrecon.core.frames import RasterGrid
from gsrecon.geom.ground import GroundParameters, GroundResult


HAVE_FOAM = shutil.which("simpleFoam") is not None
RUN_FOAM = HAVE_FOAM or bool(os.environ.get("CI"))        # in CI a missing OpenFOAM fails, not skips


def no_ground(n: int) -> GroundResult:
    """A ground result for ``n`` points with no ground point and a flat 1-pixel DTM at z = 0: for the
    buildings stage's bad-input checks, which fire before the ground is used."""
    params = GroundParameters(spacing_m=1.0, slope_p90=0.0, noise_m=0.0, cloth_resolution_m=1.0, rigidness=3,
                              class_threshold_m=0.5, height_tolerance_m=0.3, retest_cell_m=1.0)
    return GroundResult(ground=np.zeros(n, dtype=bool), low_noise=np.zeros(n, dtype=bool), dtm=np.zeros((1, 1)),
                        grid=RasterGrid(x0=0.0, y0=1.0, gsd_m=1.0, width=1, height=1), params=params, seconds={})


def plane(normal, point) -> tuple[np.ndarray, float]:
    """The plane (unit normal n, d) with n·x + d = 0 through ``point``."""
    n = np.asarray(normal, dtype=float)
    n /= np.linalg.norm(n)
    return n, -float(n @ np.asarray(point, dtype=float))


def run_with_town(town_dir: pathlib.Path, run_dir: pathlib.Path) -> pathlib.Path:
    """A run folder whose synth step is ``town_dir`` (a copy, with its manifest: ``gsrecon run`` with the
    same synth config skips the step)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    shutil.copytree(town_dir, run_dir / "synth")
    return run_dir


def scan(bounds, n: int, z, rng: np.random.Generator, noise: float = 0.03, inside=None) -> np.ndarray:
    """``n`` points drawn uniformly in the xy box ``bounds`` (xmin, ymin, xmax, ymax), those inside the shapely
    polygon ``inside`` kept, at height ``z(xy)`` plus Gaussian noise: a roof's lidar points, [N, 3]."""
    import shapely

    xy = rng.uniform(bounds[:2], bounds[2:], (n, 2))
    if inside is not None:
        xy = xy[shapely.contains_xy(inside, xy[:, 0], xy[:, 1])]
    return np.column_stack([xy, z(xy) + rng.normal(0, noise, len(xy))])
