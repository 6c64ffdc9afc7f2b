"""Deterministic 3D value noise and fractal sums (fBm), vectorised over points.

Values live on a periodic 64^3 random lattice, trilinearly interpolated
(``scipy.ndimage.map_coordinates``); octaves are offset so their lattices do not align.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

_PERIOD = 64


class ValueNoise:
    """Value noise in [0, 1] at points given in lattice units."""

    def __init__(self, seed: int):
        self.table = np.random.default_rng(seed).random((_PERIOD,) * 3)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Noise at points [N, 3] (lattice units)."""
        if len(pts) == 0:
            return np.zeros(0)
        return map_coordinates(self.table, np.asarray(pts, dtype=np.float64).T, order=1, mode="grid-wrap")

    def fbm(self, pts: np.ndarray, frequency: float, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
        """Fractal sum, roughly in [0, 1]: ``octaves`` octaves starting at ``frequency`` (1/m)."""
        total = np.zeros(len(pts))
        amp, norm, freq = 1.0, 0.0, frequency
        for k in range(octaves):
            total += amp * self(pts * freq + 17.31 * k)
            norm += amp
            amp *= gain
            freq *= 2.0
        # sums of independent octaves shrink towards 0.5: stretch back to about [0, 1]
        return np.clip(0.5 + (total / norm - 0.5) * (1.0 + 0.35 * (octaves - 1)), 0.0, 1.0)
