"""Deterministic 3D value noise and fractal sums (fBm), vectorised over points."""

from __future__ import annotations

import numpy as np


class ValueNoise:
    """Value noise on the integer lattice, smooth (quintic) interpolation, values in [0, 1]."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        self.perm = np.concatenate([rng.permutation(256)] * 2).astype(np.int64)
        self.values = rng.random(256)

    def _hash(self, ix, iy, iz):
        p = self.perm
        return p[p[p[ix & 255] + (iy & 255)] + (iz & 255)]

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Noise at points [N, 3] (lattice units)."""
        base = np.floor(pts)
        f = pts - base
        i = base.astype(np.int64)
        w = f * f * f * (f * (f * 6 - 15) + 10)
        out = np.zeros(len(pts))
        for dx in (0, 1):
            wx = w[:, 0] if dx else 1 - w[:, 0]
            for dy in (0, 1):
                wy = w[:, 1] if dy else 1 - w[:, 1]
                for dz in (0, 1):
                    wz = w[:, 2] if dz else 1 - w[:, 2]
                    out += wx * wy * wz * self.values[self._hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)]
        return out

    def fbm(self, pts: np.ndarray, frequency: float, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
        """Fractal sum, roughly in [0, 1]: ``octaves`` octaves starting at ``frequency`` (1/m)."""
        total = np.zeros(len(pts))
        amp, norm, freq = 1.0, 0.0, frequency
        for k in range(octaves):
            # offset octaves so their lattices do not line up at the origin
            total += amp * self(pts * freq + 17.31 * k)
            norm += amp
            amp *= gain
            freq *= 2.0
        return total / norm
