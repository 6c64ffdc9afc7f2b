"""The ground stage's files: ``ground.las`` (every input point with its class), ``dtm.tif`` and the report;
and the ground result read back from them."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from gsrecon.core.config import to_dict
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json, write_text
from gsrecon.core.io.atomic import read_json
from gsrecon.core.io.clouds import read_las, write_las
from gsrecon.core.io.rasters import read_geotiff, write_geotiff
from gsrecon.geom.ground.config import GROUND, LOW_NOISE, LOW_VEGETATION, GroundConfig, GroundParameters, GroundResult

GROUND_FILES = ("ground.las", "dtm.tif", "dsm.tif", "report.json", "report.md")


def surface_max(xyz: np.ndarray, grid) -> np.ndarray:
    """The highest point per cell of ``grid`` ([H, W] float64, NaN where no point falls): a DSM."""
    col, row, ok = grid.world_to_index(xyz[:, 0], xyz[:, 1])
    dsm = np.full((grid.height, grid.width), np.nan)
    np.fmax.at(dsm, (row[ok], col[ok]), xyz[ok, 2])
    return dsm


def write_ground(out_dir, cloud, result: GroundResult, *, source: str = "", config: GroundConfig | None = None) -> dict:
    """``ground.las`` (every input point in input order: a LAS input's own records with only the class
    changed, ASPRS 2 ground, 3 low vegetation, 7 low noise, 1 other),
    ``dtm.tif`` (float64, NaN nodata: :func:`read_ground` gives back the very DTM), ``dsm.tif`` (the highest
    point that is not low noise per DTM cell, NaN where none), ``report.json``/``.md``."""
    out = pathlib.Path(out_dir)
    write_las(out / "ground.las", dataclasses.replace(cloud, fields={**cloud.fields,
                                                                     "classification": result.classification}))
    write_geotiff(out / "dtm.tif", np.asarray(result.dtm, dtype=np.float64), result.grid, crs=cloud.crs,
                  nodata=float("nan"))
    keep = result.classification != LOW_NOISE
    write_geotiff(out / "dsm.tif", surface_max(cloud.xyz[keep], result.grid), result.grid, crs=cloud.crs,
                  nodata=float("nan"))
    report = {"source": source, **result.summary(), "config": to_dict(config) if config else None,
              "outputs": {"cloud": "ground.las", "dtm": "dtm.tif", "dsm": "dsm.tif"}}
    write_json(out / "report.json", report)
    p = result.params
    lines = ["# Ground filter report", "", f"source: `{source}`", "",
             "| | |", "|---|---|",
             f"| points | {report['points']} |", f"| ground | {report['ground']} ({100 * report['ground_share']:.1f} %) |",
             f"| other | {report['other']} (of which low noise {report['low_noise']}) |",
             f"| point spacing | {p.spacing_m:.2f} m |"]
    if p.cloth_resolution_m is None:
        lines += ["| method | the cloud's own classes (2 ground, 7 low noise) |"]
    else:
        lines += [f"| terrain slope p90 | {p.slope_p90:.2f} |", f"| ground noise (robust sigma) | {p.noise_m:.3f} m |",
                  f"| cloth resolution / rigidness / class threshold | {p.cloth_resolution_m:.2f} m / {p.rigidness} / "
                  f"{p.class_threshold_m:.2f} m |",
                  f"| re-test cell / height tolerance | {p.retest_cell_m:.2f} m / {p.height_tolerance_m:.2f} m |",
                  f"| points re-classified per step (re-tested cloth, then each levelling pass) | "
                  f"{', '.join(f'{100 * c:.2f} %' for c in result.changed) or '-'} |"]
        lv = report["low_vegetation"]
        lines += [f"| low vegetation (green, above the bare ground by {lv['height_m']:.2f} m) | {lv['points']} |"
                  if lv.get("ran") else f"| low vegetation | not looked for: {lv.get('reason', '-')} |"]
    lines += [f"| DTM | {result.grid.width} x {result.grid.height} px at {result.grid.gsd_m} m, "
              f"{report['dtm']['valid_pixels']} valid |", f"| time | {sum(result.seconds.values()):.1f} s |", ""]
    write_text(out / "report.md", "\n".join(lines))
    return report


def read_ground(folder, n_points: int | None = None) -> GroundResult:
    """The :class:`GroundResult` that :func:`write_ground` wrote in ``folder`` (classes from ``ground.las``, the
    DTM and its grid from ``dtm.tif``, parameters and timings from ``report.json``). ``n_points``: the cloud
    it is for must have that many points."""
    folder = pathlib.Path(folder)
    missing = [f for f in ("ground.las", "dtm.tif", "report.json") if not (folder / f).is_file()]
    if missing:
        raise InputDataError(f"{folder}: not a ground result (missing {', '.join(missing)}; "
                             f"write one with `gsrecon ground CLOUD --out {folder}`)")
    report = read_json(folder / "report.json")
    cls = read_las(folder / "ground.las").fields["classification"]
    if n_points is not None and len(cls) != n_points:
        raise InputDataError(f"{folder / 'ground.las'}: {len(cls)} points, but the cloud has {n_points}: "
                             f"the ground result belongs to another cloud")
    dtm_r = read_geotiff(folder / "dtm.tif")
    dtm, grid = dtm_r.array, dtm_r.grid
    try:
        params = GroundParameters(**report["parameters"])
    except (KeyError, TypeError) as e:
        raise InputDataError(f"{folder / 'report.json'}: no ground parameters ({e})") from None
    return GroundResult(ground=cls == GROUND, low_noise=cls == LOW_NOISE, dtm=np.asarray(dtm, dtype=np.float64),
                        grid=grid, params=params, seconds=dict(report.get("seconds", {})),
                        changed=list(report.get("changed_per_step", [])), wall_feet=int(report.get("wall_feet", 0)),
                        not_last=int(report.get("not_last_returns", 0)),
                        low_vegetation=cls == LOW_VEGETATION,
                        low_vegetation_info=dict(report.get("low_vegetation", {})))
