"""Precision analysis of a model against field measurements (the fusion paper, section 7).

For each measured pair of named points, delta = measured - model distance, and
sigma = sqrt(sum(delta^2) / (n - 1)) (the standard form; the paper's eq. 4 prints |delta|
without the square, a text-extraction error).
"""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import require_file


@dataclasses.dataclass
class PrecisionTable:
    rows: list[dict]      # number, measured_m, model_m, delta_m
    sigma_m: float

    def to_csv(self) -> str:
        lines = ["number,measured_distance_m,model_distance_m,delta_m,sigma_m"]
        for i, r in enumerate(self.rows):
            s = f"{self.sigma_m:.5f}" if i == 0 else ""
            lines.append(f"{r['number']},{r['measured_m']:.4f},{r['model_m']:.4f},{r['delta_m']:.4f},{s}")
        return "\n".join(lines) + "\n"

    def to_markdown(self) -> str:
        out = ["| number | Measured distance (m) | Model distance (m) | Δ (m) | σ (m) |", "|---|---|---|---|---|"]
        for i, r in enumerate(self.rows):
            s = f"{self.sigma_m:.5f}" if i == 0 else ""
            out.append(f"| {r['number']} | {r['measured_m']:.4f} | {r['model_m']:.4f} | {r['delta_m']:+.4f} | {s} |")
        return "\n".join(out) + "\n"


def read_named_points(path) -> dict[str, np.ndarray]:
    """CSV ``name, x, y, z``: points picked on the model."""
    path = require_file(path)
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        missing = [c for c in ("name", "x", "y", "z") if c not in (r.fieldnames or [])]
        if missing:
            raise InputDataError(f"{path}: missing column(s) {', '.join(missing)}; expected name,x,y,z")
        pts = {}
        for line, row in enumerate(r, start=2):
            try:
                pts[row["name"].strip()] = np.array([float(row[c]) for c in "xyz"])
            except ValueError:
                raise InputDataError(f"{path}:{line}: non-numeric coordinate") from None
    return pts


def read_measurements(path) -> list[tuple[str, str, float]]:
    """CSV ``from, to, measured_m``: distances measured in the field."""
    path = require_file(path)
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        missing = [c for c in ("from", "to", "measured_m") if c not in (r.fieldnames or [])]
        if missing:
            raise InputDataError(f"{path}: missing column(s) {', '.join(missing)}; expected from,to,measured_m")
        out = []
        for line, row in enumerate(r, start=2):
            try:
                out.append((row["from"].strip(), row["to"].strip(), float(row["measured_m"])))
            except ValueError:
                raise InputDataError(f"{path}:{line}: non-numeric distance") from None
    return out


def precision_table(model_points: dict[str, np.ndarray], measured: list[tuple[str, str, float]]) -> PrecisionTable:
    if len(measured) < 2:
        raise InputDataError(f"sigma needs at least 2 measured distances, got {len(measured)}")
    rows = []
    for a, b, d in measured:
        for name in (a, b):
            if name not in model_points:
                raise InputDataError(f"point {name!r} is measured but not on the model "
                                     f"(model points: {', '.join(sorted(model_points))})")
        dm = float(np.linalg.norm(model_points[a] - model_points[b]))
        rows.append({"number": f"{a}{b}", "measured_m": d, "model_m": dm, "delta_m": d - dm})
    deltas = np.array([r["delta_m"] for r in rows])
    return PrecisionTable(rows, math.sqrt(float((deltas**2).sum()) / (len(deltas) - 1)))
