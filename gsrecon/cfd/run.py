"""``gsrecon cfd run``: an OpenFOAM case from :mod:`gsrecon.cfd.case` meshed, checked and solved.

blockMesh -> surfaceFeatureExtract -> snappyHexMesh -> checkMesh (any failed check is our error) ->
decomposePar (np > 1) -> simpleFoam (under mpirun with np > 1; a progress bar over its iterations, and the
residuals) -> reconstructPar. A case that has a mesh and written times is resumed: the mesh is kept and
simpleFoam starts from its latest written time (``startFrom latestTime``); a case that converged or reached its
iteration cap returns its stored results. Results: the speed at every
monitoring point of the last iteration, in the case and the world frame, and its ratio to the reference
speed (eq. 21: r = V_ped / V_ref, V_ref = ``u_ref_ms`` at ``z_ref_m``), in ``results.csv`` and
``results.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import pathlib
import re
import shutil
import time

import numpy as np
import shapely

from gsrecon.cfd.foam import RESIDUAL, OpenFoamError, parse_residuals, run_program
from gsrecon.cfd.physics import PEDESTRIAN
from gsrecon.cfd.terrain import follow_terrain
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import atomic_path, write_json
from gsrecon.core.runtime import progress

MESH_STEPS = ("blockMesh", "surfaceFeatureExtract", "snappyHexMesh", "checkMesh")


@dataclasses.dataclass
class CaseRun:
    case: pathlib.Path
    cells: int
    iterations: int
    converged: bool
    residual_drop: dict          # field -> orders of magnitude from the first iteration to the last
    timings: dict
    speeds: np.ndarray           # [P] |U| at the monitoring points
    ratios: np.ndarray           # [P] |U| / u_ref
    sample_points: int = 0       # cells of the pedestrian-level sample in the densified zone (sample.csv)
    unsteadiness: dict = dataclasses.field(default_factory=dict)   # the probes' movement at the end

    def summary(self) -> dict:
        drops = [v for v in self.residual_drop.values() if v is not None]
        return {"cells": self.cells, "iterations": self.iterations, "converged": self.converged,
                "residual_drop_min_orders": round(min(drops), 2) if drops else None,
                "points": int(len(self.ratios)),
                "ratio_median": round(float(np.median(self.ratios)), 4) if len(self.ratios) else None,
                "ratio_max": round(float(self.ratios.max()), 4) if len(self.ratios) else None,
                "sample_points": self.sample_points,
                "probe_sd_median_ms": self.unsteadiness.get("median_ms"),
                "seconds": round(sum(self.timings.values()), 1)}


def _has_mesh(case: pathlib.Path) -> bool:
    return (case / "constant/polyMesh/owner").is_file() and (case / "log.checkMesh").is_file()


def _written_times(case: pathlib.Path) -> list[float]:
    out = []
    for d in case.iterdir():
        try:
            t = float(d.name)
        except ValueError:
            continue
        if d.is_dir() and t > 0:
            out.append(t)
    return sorted(out)


def mesh_case(case, *, np_: int = 1) -> dict:
    """Mesh ``case`` and check it; returns the seconds per step and the cell count."""
    case = pathlib.Path(case)
    timings = {}
    for step in MESH_STEPS:
        args = ("-overwrite",) if step == "snappyHexMesh" else ()
        timings[step] = run_program(case, step, *args).seconds
        if step == "blockMesh" and (case / "terrain.npz").is_file():      # the background onto the terrain
            t0 = time.perf_counter()
            follow_terrain(case)
            timings["terrain"] = round(time.perf_counter() - t0, 2)
    if (case / "system/topoSetDict").is_file():          # the tree crowns' cell zone
        timings["topoSet"] = run_program(case, "topoSet").seconds
    return {"timings": timings, "cells": checked_cells(case / "log.checkMesh")}


def checked_cells(log_path) -> int:
    """The cell count of a checkMesh log; a failed check is an :class:`OpenFoamError` naming the checks."""
    log_path = pathlib.Path(log_path)
    check = log_path.read_text(errors="replace")
    m = re.search(r"Failed (\d+) mesh checks", check)
    if m:
        bad = [s.strip() for s in check.splitlines() if s.strip().startswith("***")]
        raise OpenFoamError(f"checkMesh failed {m.group(1)} check(s) on {log_path.parent}: " + "; ".join(bad)
                            + f" (see {log_path})")
    cells = re.search(r"^\s*cells:\s+(\d+)", check, re.M)
    return int(cells.group(1)) if cells else 0


def run_case(case, *, np_: int = 1, restart: bool = False) -> CaseRun:
    """Mesh (unless meshed), solve and read the results of ``case`` (written by ``write_case``)."""
    case = pathlib.Path(case)
    info_path = case / "case.json"
    if not info_path.is_file():
        raise InputDataError(f"{case}: not a gsrecon CFD case (no case.json; write one with `gsrecon cfd case`)")
    info = json.loads(info_path.read_text())
    cfg = info["config"]
    if restart:
        for t in _written_times(case):
            shutil.rmtree(case / _time_name(case, t))
        shutil.rmtree(case / "postProcessing", ignore_errors=True)
    stored = _finished(case, int(cfg["iterations"])) if not restart else None
    if stored is not None:
        return stored
    timings = {}
    if _has_mesh(case) and not restart:
        cells = checked_cells(case / "log.checkMesh")
    else:
        if info.get("empty"):
            timings["blockMesh"] = run_program(case, "blockMesh").seconds
            timings["checkMesh"] = run_program(case, "checkMesh").seconds
            cells = int(info["mesh"]["background_cells"])
        else:
            m = mesh_case(case, np_=np_)
            timings.update(m["timings"])
            cells = m["cells"]
    start = max(_written_times(case), default=0.0)
    total = int(cfg["iterations"])
    bar = progress(total=total, desc=f"simpleFoam {case.name}", unit="it")
    bar.update(int(start))

    def on_line(line: str, _seen=[int(start)]):
        s = line.strip()
        if s.startswith("Time = "):
            try:
                t = int(float(s[7:]))
            except ValueError:
                return
            bar.update(max(0, t - _seen[0]))
            _seen[0] = t
        elif "Solving for p," in s:              # the pressure's initial residual beside the bar
            m = RESIDUAL.search(s)
            if m:
                bar.set_postfix_str(f"p residual {float(m.group(2)):.1e}", refresh=False)

    try:
        if np_ > 1:
            timings["decomposePar"] = run_program(case, "decomposePar", "-force").seconds
            timings["simpleFoam"] = run_program(case, "simpleFoam", np=np_, on_line=on_line).seconds
            timings["reconstructPar"] = run_program(case, "reconstructPar", "-latestTime").seconds
        else:
            timings["simpleFoam"] = run_program(case, "simpleFoam", on_line=on_line).seconds
    finally:
        bar.close()
    text = (case / "log.simpleFoam").read_text(errors="replace")
    rows = parse_residuals(text.splitlines())
    done = int(rows[-1]["time"]) if rows else int(start)
    converged = "solution converged in" in text          # SIMPLE's residual control was met
    drop = {}
    if rows:
        for f in ("Ux", "Uy", "Uz", "p", "k", "omega"):
            a, b = rows[0].get(f), rows[-1].get(f)
            drop[f] = math.log10(a / b) if a and b and a > 0 and b > 0 else None
    series = read_probe_series(case)
    speeds = series[-1]
    if len(speeds) != len(info["probes_case"]):
        raise OpenFoamError(f"{case}: simpleFoam sampled {len(speeds)} of the {len(info['probes_case'])} monitoring "
                            f"points (the others fell outside the mesh, inside a building's cells)")
    ratios = speeds / float(cfg["u_ref_ms"])
    sample = 0 if info.get("empty") else write_sample(case, info)
    res = CaseRun(case, cells, done, converged, drop, timings, speeds, ratios, sample, unsteadiness(series))
    _write_results(case, info, res)
    return res


def solved_case(case: pathlib.Path) -> tuple[dict, dict]:
    info, res = case / "case.json", case / "results.json"
    if not info.is_file() or not res.is_file():
        raise InputDataError(f"{case}: not a solved gsrecon CFD case (needs case.json and results.json; run "
                             f"`gsrecon cfd` with --cells coarse, base and fine)")
    return json.loads(info.read_text()), json.loads(res.read_text())


def read_cfd_run(cfd_dir) -> dict:
    """``cfd.json`` of the cfd stage's folder ``cfd_dir`` (its cases and buildings); a clear error elsewhere."""
    index = pathlib.Path(cfd_dir) / "cfd.json"
    if not index.is_file():
        raise InputDataError(f"{cfd_dir}: not a cfd stage folder (no cfd.json; run `gsrecon cfd` first)")
    return json.loads(index.read_text())


def _finished(case: pathlib.Path, total: int) -> CaseRun | None:
    """The stored run of a case that converged or reached its iteration cap (None otherwise)."""
    path = case / "results.json"
    if not path.is_file():
        return None
    r = json.loads(path.read_text())
    s = r["summary"]
    if not (s["converged"] or s["iterations"] >= total):
        return None
    return CaseRun(case, s["cells"], s["iterations"], s["converged"], r["residual_drop_orders"], r["timings"],
                   np.asarray(r["speeds_ms"]), np.asarray(r["ratios"]), s.get("sample_points", 0),
                   r.get("unsteadiness", {}))


def _time_name(case: pathlib.Path, t: float) -> str:
    for d in case.iterdir():
        try:
            if float(d.name) == t:
                return d.name
        except ValueError:
            continue
    raise FileNotFoundError(t)


VEC = re.compile(r"\(([^()]+)\)")


def read_probe_series(case) -> np.ndarray:
    """|U| at every probe at every iteration the ``probes`` function object wrote (all its time folders, a
    resumed run's included): [T, P]."""
    root = pathlib.Path(case) / "postProcessing" / "probes"
    files = sorted(root.glob("*/U"), key=lambda p: float(p.parent.name))
    if not files:
        raise OpenFoamError(f"{case}: simpleFoam wrote no probe values (postProcessing/probes/*/U)")
    rows = {}
    for f in files:
        for line in f.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                vecs = np.array([[float(v) for v in m.split()] for m in VEC.findall(line)])
                rows[float(line.split(None, 1)[0])] = np.linalg.norm(vecs, axis=1)
    if not rows:
        raise OpenFoamError(f"{root}: the probe files hold no values")
    return np.stack([rows[k] for k in sorted(rows)])


def read_probe_speeds(case) -> np.ndarray:
    """|U| at every probe at the last iteration."""
    return read_probe_series(case)[-1]


def unsteadiness(series: np.ndarray, share: float = 0.2) -> dict:
    """How much the probe speeds still move over the last ``share`` of the iterations (a run stopped at its
    cap oscillates about a state): the standard deviation of each point's speed there, its median and
    maximum, in m/s: the iterative error the mesh changes of a GCI must exceed."""
    tail = series[-max(2, int(round(share * len(series)))):]
    sd = tail.std(axis=0)
    return {"iterations": int(len(tail)), "median_ms": round(float(np.median(sd)), 5),
            "max_ms": round(float(sd.max()), 5)}


def read_pedestrian(case) -> np.ndarray:
    """The pedestrian-level sample of the last written time: [S, 6] rows of the ground face's centre (case
    frame) and the velocity of the cell ``probe_height_m`` above it."""
    root = pathlib.Path(case) / "postProcessing" / PEDESTRIAN
    files = sorted(root.glob("*/U_ped.raw"), key=lambda p: float(p.parent.name))
    if not files:
        raise OpenFoamError(f"{case}: simpleFoam wrote no pedestrian-level sample ({root}/*/U_ped.raw)")
    rows = np.loadtxt(files[-1], comments="#", ndmin=2)
    if rows.shape[1] != 6:
        raise OpenFoamError(f"{files[-1]}: expected columns x y z U_x U_y U_z, got {rows.shape[1]}")
    return rows


def write_sample(case: pathlib.Path, info: dict) -> int:
    """``sample.csv``: the pedestrian-level sample inside the densified zone and off the buildings'
    footprints, in the world frame (z: the sample's height), with its speed and speed ratio. Returns its
    row count."""
    rows = read_pedestrian(case)
    cfg = info["config"]
    xy = rows[:, :2]
    keep = np.hypot(xy[:, 0], xy[:, 1]) <= info["domain"]["radius_m"]
    foot = shapely.union_all([shapely.Polygon(p) for p in info.get("footprints_case", [])])
    keep &= ~shapely.contains_xy(foot, xy[:, 0], xy[:, 1])
    rows = rows[keep]
    R, origin = np.asarray(info["rotation"]), np.asarray(info["origin"])
    world = np.column_stack([rows[:, :2] @ R + origin[:2], rows[:, 2] + float(cfg["probe_height_m"]) + origin[2]])
    speed = np.linalg.norm(rows[:, 3:6], axis=1)
    with atomic_path(case / "sample.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["x", "y", "z", "speed_ms", "ratio"])
            for p, s in zip(world, speed):
                w.writerow([f"{p[0]:.3f}", f"{p[1]:.3f}", f"{p[2]:.3f}", f"{s:.4f}", f"{s / float(cfg['u_ref_ms']):.4f}"])
    return int(len(rows))


def read_sample(case) -> np.ndarray | None:
    """``sample.csv`` of a solved case as [S, 5] (x, y, z, speed, ratio); None where the case has none."""
    path = pathlib.Path(case) / "sample.csv"
    if not path.is_file():
        return None
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _write_results(case: pathlib.Path, info: dict, res: CaseRun) -> None:
    world = np.asarray(info.get("probes_world", info["probes_case"]), dtype=np.float64)
    local = np.asarray(info["probes_case"], dtype=np.float64)
    with atomic_path(case / "results.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["point", "x", "y", "z", "x_case", "y_case", "z_case", "speed_ms", "ratio"])
            for i, (p, q, s, r) in enumerate(zip(world, local, res.speeds, res.ratios)):
                w.writerow([i, *(f"{v:.3f}" for v in p), *(f"{v:.3f}" for v in q), f"{s:.4f}", f"{r:.4f}"])
    write_json(case / "results.json", {"summary": res.summary(), "timings": res.timings,
                                       "residual_drop_orders": res.residual_drop, "unsteadiness": res.unsteadiness,
                                       "speeds_ms": res.speeds.tolist(), "ratios": res.ratios.tolist()})
