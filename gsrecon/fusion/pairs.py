"""Homonymous point pairs: ``name, xs, ys, zs, xt, yt, zt`` (source and target coordinates)."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import require_file

PAIR_COLUMNS = ["name", "xs", "ys", "zs", "xt", "yt", "zt"]


@dataclasses.dataclass(frozen=True)
class PointPairs:
    names: list[str]
    source: np.ndarray  # [N, 3]
    target: np.ndarray  # [N, 3]


def read_pairs(path) -> PointPairs:
    path = require_file(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in PAIR_COLUMNS if c not in cols]
        if missing:
            raise InputDataError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(PAIR_COLUMNS)}")
        names, src, dst = [], [], []
        for line, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
            try:
                vals = [float(row[c]) for c in PAIR_COLUMNS[1:]]
            except ValueError:
                raise InputDataError(f"{path}:{line}: non-numeric coordinate in {row}") from None
            names.append(row["name"] or f"#{line}")
            src.append(vals[:3])
            dst.append(vals[3:])
    if not names:
        raise InputDataError(f"{path}: no point pairs")
    return PointPairs(names, np.asarray(src), np.asarray(dst))
