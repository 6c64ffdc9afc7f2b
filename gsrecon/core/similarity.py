"""The 7-parameter similarity X = mu * R * x + T, solved in closed form (Umeyama 1991).

One solver for every stage that needs it: coarse registration from homonymous point pairs
(fusion), georeferencing an SfM model from known camera centres (sfm), and the scaled ICP
steps.

Angles follow eq. 3 of the fusion paper (rotations about Z, Y, X):
R(alpha, beta, gamma) = Rx(alpha) @ Ry(beta) @ Rz(gamma) with the passive (frame) rotations

    Rx(a) = [[1, 0, 0], [0, cos a, sin a], [0, -sin a, cos a]]
    Ry(b) = [[cos b, 0, -sin b], [0, 1, 0], [sin b, 0, cos b]]
    Rz(c) = [[cos c, sin c, 0], [-sin c, cos c, 0], [0, 0, 1]]

which multiplies out to the paper's matrix (its printed element (2, 1) reads sin(beta) where
the product gives sin(gamma): -cos a sin c + sin a sin b cos c; we implement the product).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import InputDataError, check_shape


@dataclasses.dataclass(frozen=True)
class Similarity:
    """x -> scale * R @ x + t."""

    scale: float
    R: np.ndarray   # [3, 3]
    t: np.ndarray   # [3]

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, M) -> "Similarity":
        M = np.asarray(M, dtype=np.float64)
        A = M[:3, :3]
        s = float(np.cbrt(np.linalg.det(A)))
        if not s > 0:
            raise InputDataError("matrix is not a similarity (non-positive determinant)")
        return cls(s, A / s, M[:3, 3].copy())

    @property
    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def apply(self, pts: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(pts, dtype=np.float64) @ self.R.T + self.t

    def compose(self, first: "Similarity") -> "Similarity":
        """self after first."""
        return Similarity(self.scale * first.scale, self.R @ first.R, self.scale * self.R @ first.t + self.t)

    def inverse(self) -> "Similarity":
        Ri = self.R.T
        return Similarity(1.0 / self.scale, Ri, -(Ri @ self.t) / self.scale)

    def angles_deg(self) -> tuple[float, float, float]:
        """(alpha, beta, gamma) of eq. 3, degrees."""
        return tuple(math.degrees(a) for a in rotation_to_angles(self.R))

    def to_json(self) -> dict:
        a, b, g = self.angles_deg()
        return {"matrix": self.matrix.tolist(), "scale": self.scale,
                "rotation_deg": {"alpha": a, "beta": b, "gamma": g}, "translation": self.t.tolist()}


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])


def _ry(b):
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def _rz(g):
    c, s = math.cos(g), math.sin(g)
    return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def angles_to_rotation(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """R(alpha, beta, gamma) of eq. 3 (radians)."""
    return _rx(alpha) @ _ry(beta) @ _rz(gamma)


def rotation_to_angles(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`angles_to_rotation` (radians); beta in [-pi/2, pi/2]."""
    R = np.asarray(R)
    beta = math.asin(float(np.clip(-R[0, 2], -1.0, 1.0)))
    if abs(math.cos(beta)) > 1e-9:
        alpha = math.atan2(R[1, 2], R[2, 2])
        gamma = math.atan2(R[0, 1], R[0, 0])
    else:  # gimbal lock: only alpha - gamma (or alpha + gamma) is defined; put it all in alpha
        gamma = 0.0
        alpha = math.atan2(-R[2, 1], R[1, 1])
    return alpha, beta, gamma


@dataclasses.dataclass(frozen=True)
class SimilarityFit:
    transform: Similarity
    residuals: np.ndarray   # [N] |mu R x + T - X| per pair, metres (target units)
    rmse: float


def solve_similarity(src, dst, *, with_scale: bool = True, weights=None,
                     names: list[str] | None = None) -> SimilarityFit:
    """Least-squares similarity mapping ``src`` [N, 3] onto ``dst`` [N, 3] (Umeyama).

    Raises :class:`InputDataError` for fewer than 3 pairs, duplicated points, or points that
    are (nearly) collinear, where the rotation is not determined.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    check_shape("src", src, (None, 3))
    check_shape("dst", dst, (src.shape[0], 3))
    n = len(src)
    if n < 3:
        raise InputDataError(f"a similarity needs at least 3 point pairs, got {n}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputDataError("point pairs contain NaN or inf")
    label = (lambda i: names[i]) if names else (lambda i: f"#{i}")
    for pts, side in ((src, "source"), (dst, "target")):
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        i, j = np.nonzero(np.triu(d < 1e-9 * max(1.0, np.abs(pts).max()), 1))
        if len(i):
            raise InputDataError(f"pairs {label(i[0])} and {label(j[0])} have the same {side} point")
        c = pts - pts.mean(0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[1] < 1e-6 * sv[0]:
            raise InputDataError(f"the {side} points are collinear: the rotation about their line is undetermined")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    cs, cd = src - mu_s, dst - mu_d
    cov = (cd * w[:, None]).T @ cs
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = float((w * (cs**2).sum(1)).sum())
    scale = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    T = Similarity(scale, R, t)
    res = np.linalg.norm(T.apply(src) - dst, axis=1)
    return SimilarityFit(T, res, float(np.sqrt(np.mean(res**2))))
