"""Mesh convergence by Roache's grid convergence index (the splatting paper's eqs. 17-19).

Three solutions of one variable at one point, on the fine, base and coarse meshes (F, B, C) whose cell
sizes grow by a constant ratio r:

    p    = ln[(f_C - f_B) / (f_B - f_F)] / ln r                 observed order of accuracy
    e_ij = |(f_j - f_i) / f_i|                                  relative change between two meshes
    G_F  = 100 Fs e_FB / (r^p - 1)                              (17), Fs = 1.25
    G_B  = 100 Fs e_BC / (r^p - 1)                              (18)
    G_C  = r^p G_B                                              (19)

and, as Roache recommends, the Richardson extrapolation f_exact = f_F + (f_F - f_B) / (r^p - 1) and the
asymptotic-range check G_B / (r^p G_F), which is 1 when the three meshes are in the asymptotic range.
Convergence is ``monotone`` when (f_C - f_B) / (f_B - f_F) > 1 (p > 0), ``divergent`` when that ratio lies
in (0, 1] (the change grows with refinement), ``oscillatory`` when it is negative, and ``converged`` when
the fine and base values agree to rounding; the index is given for monotone points only.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from gsrecon.cfd.run import solved_case
from gsrecon.core.errors import InputDataError

FS = 1.25


@dataclasses.dataclass(frozen=True)
class Gci:
    f_fine: float
    f_base: float
    f_coarse: float
    r: float
    convergence: str             # monotone | divergent | oscillatory | converged
    p: float                     # observed order (NaN unless monotone)
    gci_fine_pct: float          # G_F
    gci_base_pct: float          # G_B
    gci_coarse_pct: float        # G_C
    extrapolated: float          # Richardson's f_exact (NaN unless monotone)
    asymptotic_ratio: float      # G_B / (r^p G_F); 1 in the asymptotic range

    def to_json(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in dataclasses.asdict(self).items()}


def gci(f_fine: float, f_base: float, f_coarse: float, r: float, *, fs: float = FS, rtol: float = 1e-9) -> Gci:
    """The GCI of one variable at one point from its fine, base and coarse values (cell ratio ``r``)."""
    if not r > 1:
        raise InputDataError(f"GCI needs a refinement ratio r > 1, got {r}")
    f = np.array([f_fine, f_base, f_coarse], dtype=np.float64)
    if not np.isfinite(f).all():
        raise InputDataError(f"GCI of non-finite values {f.tolist()}")
    scale = max(abs(f).max(), 1e-300)
    d_fb, d_bc = f[1] - f[0], f[2] - f[1]
    nan = float("nan")
    if abs(d_fb) <= rtol * scale:
        return Gci(*f, r, "converged", nan, 0.0, 100 * fs * _rel(f[2], f[1]), nan, float(f[0]), nan)
    ratio = d_bc / d_fb
    if ratio <= 0:
        return Gci(*f, r, "oscillatory", nan, nan, nan, nan, nan, nan)
    p = math.log(ratio) / math.log(r)
    rp = r ** p
    if ratio <= 1 + 1e-12:          # the change grows as the mesh is refined: no order, no index
        return Gci(*f, r, "divergent", p, nan, nan, nan, nan, nan)
    g_f = 100 * fs * _rel(f[1], f[0]) / (rp - 1)
    g_b = 100 * fs * _rel(f[2], f[1]) / (rp - 1)
    g_c = rp * g_b
    extra = f[0] + (f[0] - f[1]) / (rp - 1)
    return Gci(*f, r, "monotone", p, g_f, g_b, g_c, float(extra), g_b / (rp * g_f) if g_f > 0 else nan)


def _rel(fj: float, fi: float) -> float:
    """e_ij = |(f_j - f_i) / f_i|."""
    return abs((fj - fi) / fi) if fi != 0 else float("inf")


def gci_table(fine: dict, base: dict, coarse: dict, r: float) -> dict:
    """Per variable (the keys of ``fine``, each an array over the monitoring points): every point's
    :class:`Gci` and the paper's Table 3 summary (points by convergence, and the maximum and median of
    G_F over the monotone points)."""
    out = {}
    for name in fine:
        a, b, c = (np.asarray(d[name], dtype=np.float64) for d in (fine, base, coarse))
        if not a.shape == b.shape == c.shape:
            raise InputDataError(f"GCI: {name} has {a.shape}, {b.shape}, {c.shape} values on the three meshes")
        rows = [gci(x, y, z, r) for x, y, z in zip(a, b, c)]
        mono = [g for g in rows if g.convergence == "monotone"]
        gf = np.array([g.gci_fine_pct for g in mono])
        out[name] = {"points": [g.to_json() for g in rows],
                     "summary": {"n": len(rows), "monotone": len(mono),
                                 "oscillatory": sum(g.convergence == "oscillatory" for g in rows),
                                 "divergent": sum(g.convergence == "divergent" for g in rows),
                                 "converged": sum(g.convergence == "converged" for g in rows),
                                 "gci_fine_max_pct": float(gf.max()) if len(gf) else None,
                                 "gci_fine_median_pct": float(np.median(gf)) if len(gf) else None,
                                 "p_median": float(np.median([g.p for g in mono])) if mono else None}}
    return out


def case_gci(coarse, base, fine) -> dict:
    """The GCI of the speed at the monitoring points of three solved cases (``gsrecon cfd`` with ``--cells``
    coarse, base and fine): their refinement ratio r from the background cells, and :func:`gci_table`. The
    cases must share their monitoring points in plan (on terrain their heights follow each mesh's ground)
    and shrink by one ratio."""
    cases = [pathlib.Path(c) for c in (coarse, base, fine)]
    (ic, rc), (ib, rb), (if_, rf) = (solved_case(c) for c in cases)
    plan = [np.asarray(i["probes_case"], dtype=np.float64)[:, :2] for i in (ic, ib, if_)]
    if not (plan[0].shape == plan[1].shape == plan[2].shape and np.allclose(plan[0], plan[1], atol=1e-3)
            and np.allclose(plan[1], plan[2], atol=1e-3)):
        raise InputDataError(f"{', '.join(map(str, cases))}: the three cases have different monitoring points "
                             f"(they must be the same buildings, direction and monitor spacing)")
    ratios = (ic["mesh"]["cell_m"] / ib["mesh"]["cell_m"], ib["mesh"]["cell_m"] / if_["mesh"]["cell_m"])
    if abs(ratios[0] - ratios[1]) > 0.02 * ratios[1] or min(ratios) <= 1:
        raise InputDataError(f"the cell sizes {ic['mesh']['cell_m']:.3f}, {ib['mesh']['cell_m']:.3f}, "
                             f"{if_['mesh']['cell_m']:.3f} m do not shrink by one ratio r > 1 (coarse, base, fine)")
    r = float(np.mean(ratios))
    out = gci_table({"speed": rf["speeds_ms"]}, {"speed": rb["speeds_ms"]}, {"speed": rc["speeds_ms"]}, r)
    return {"r": r, "cells": [rc["summary"]["cells"], rb["summary"]["cells"], rf["summary"]["cells"]],
            "cases": [str(c) for c in cases], "variables": out}
