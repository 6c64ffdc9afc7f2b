"""``gsrecon cfd-comfort``: pedestrian wind comfort from the solved cases and a station's wind records
(the splatting paper's section 4.2).

Station records (a CSV with a header; columns ``direction_deg``, where the wind comes from, and
``speed_ms`` at the reference height; any other column is ignored) are hourly means or daily maxima
(``records``). Each record goes to the simulated direction whose sector (``sector_deg`` wide, 30 as the
paper's) holds it; records of no simulated sector count as calm (``comfort.json`` gives the share simulated). Per direction θ: its frequency A_θ (its
share of the records) and a Weibull distribution of its speeds, with shape k_θ, scale c_θ and location μ_θ
(scipy's maximum likelihood; ``location: fit`` as eq. 20 has it, or ``zero``). At a point whose speed ratio
for θ is r (eq. 21), the pedestrian speed exceeds V when the station speed exceeds V / r, so (eq. 20)

    P(V_ped > V) = sum_θ A_θ exp(-((V / r_θ - μ_θ) / c_θ)^k_θ)      (A_θ where V / r_θ <= μ_θ).

Criteria:

* ``paper`` (Table 4, the extended land Beaufort scale): category I..IV when the exceedances of its three
  thresholds happen at most 52, 12 and 1 times a year (hourly records: P x 8760 hours; daily maxima:
  P x 365 days), else V.
* ``nen8100`` (NEN 8100): comfort class A..E by P(V > 5 m/s) below 2.5, 5, 10, 20 %, else E; danger
  "limited risk" above 0.05 % and "dangerous" above 0.3 % for P(V > 15 m/s).
* ``lawson`` (Lawson LDDC): A sitting, B standing, C strolling, D business walking where the speed exceeded
  5 % of the time is at most 4, 6, 8, 10 m/s, else E uncomfortable; safety: "unsafe for frail pedestrians
  and cyclists" where 15 m/s is exceeded more than 0.022 % of the time (about 2 hours a year), "unsafe for
  all" for 20 m/s. The mean speed stands for the gust-equivalent mean (RANS gives no gusts).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import pathlib

import numpy as np

from gsrecon.cfd.geometry import footprints, load_geometry
from gsrecon.cfd.pictures import comfort_picture
from gsrecon.cfd.run import read_cfd_run
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import atomic_path, write_json
from gsrecon.core.io.rasters import read_raster

TABLE4 = {"I": (3.6, 5.4, 15.2), "II": (5.4, 7.6, 15.2), "III": (7.6, 9.9, 15.2), "IV": (9.9, 12.5, 15.2)}
TABLE4_TIMES = (52, 12, 1)          # times a year each threshold may be exceeded
NEN_CLASSES = (("A", 0.025), ("B", 0.05), ("C", 0.10), ("D", 0.20))
PER_YEAR = {"hourly": 8760, "daily": 365}
LAWSON_CLASSES = (("A", 4.0), ("B", 6.0), ("C", 8.0), ("D", 10.0))   # sitting, standing, strolling, walking
LAWSON_COMFORT_P = 0.05
LAWSON_SAFETY = ((20.0, "unsafe for all"), (15.0, "unsafe for frail pedestrians and cyclists"))
LAWSON_SAFETY_P = 0.00022
CRITERIA = ("paper", "nen8100", "lawson")


@dataclasses.dataclass(frozen=True)
class ComfortConfig:
    records: str = "hourly"          # hourly means | daily maxima
    criteria: str = "paper"          # paper (Table 4) | nen8100 | lawson (LDDC)
    location: str = "fit"            # the Weibull location: fit (eq. 20) | zero
    min_records: int = 20            # a direction with fewer records is dropped (with a warning)
    sector_deg: float = 30.0         # a record counts for the simulated direction within half of this

    def __post_init__(self):
        if self.records not in PER_YEAR:
            raise ConfigError(f"comfort.records must be hourly or daily, got {self.records!r}")
        if self.criteria not in CRITERIA:
            raise ConfigError(f"comfort.criteria must be one of {', '.join(CRITERIA)}, got {self.criteria!r}")
        if not 0 < self.sector_deg <= 360:
            raise ConfigError(f"comfort.sector_deg must be in (0, 360], got {self.sector_deg}")
        if self.location not in ("fit", "zero"):
            raise ConfigError(f"comfort.location must be fit or zero, got {self.location!r}")


@dataclasses.dataclass(frozen=True)
class Weibull:
    k: float
    c: float
    mu: float = 0.0

    def exceedance(self, v) -> np.ndarray:
        """P(speed > v)."""
        x = np.maximum(np.asarray(v, dtype=np.float64) - self.mu, 0.0) / self.c
        return np.exp(-x ** self.k)


def read_station(path) -> tuple[np.ndarray, np.ndarray]:
    """(directions in degrees, speeds in m/s) of a station CSV; missing columns or bad values are errors."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputDataError(f"{path}: no such station file")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in ("direction_deg", "speed_ms") if c not in cols]
        if missing:
            raise InputDataError(f"{path}: missing column(s) {', '.join(missing)} (has {', '.join(cols) or 'none'}); "
                                 f"a station file has a header with direction_deg and speed_ms")
        d, s = [], []
        for i, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k}
            try:
                d.append(float(row["direction_deg"]))
                s.append(float(row["speed_ms"]))
            except (TypeError, ValueError):
                raise InputDataError(f"{path}: line {i}: direction_deg and speed_ms must be numbers, got "
                                     f"{row.get('direction_deg')!r}, {row.get('speed_ms')!r}") from None
    d, s = np.asarray(d), np.asarray(s)
    if len(s) == 0:
        raise InputDataError(f"{path}: no records")
    if (s < 0).any() or not np.isfinite(s).all():
        raise InputDataError(f"{path}: speeds must be finite and >= 0")
    return np.mod(d, 360.0), s


def fit_weibull(speeds, *, location: str = "fit") -> Weibull:
    """Maximum-likelihood Weibull of ``speeds`` (location fitted below the smallest speed, or zero)."""
    from scipy import stats

    v = np.asarray(speeds, dtype=np.float64)
    v = v[v > 0]
    if len(v) < 3:
        raise InputDataError(f"a Weibull fit needs at least 3 non-zero speeds, got {len(v)}")
    if location == "zero":
        k, _, c = stats.weibull_min.fit(v, floc=0.0)
        return Weibull(float(k), float(c), 0.0)
    k, mu, c = stats.weibull_min.fit(v)
    if not (mu < v.min() and math.isfinite(k) and k > 0):
        k, _, c = stats.weibull_min.fit(v, floc=0.0)
        mu = 0.0
    return Weibull(float(k), float(c), float(mu))


def nearest_direction(d, simulated, sector_deg: float = 360.0) -> np.ndarray:
    """Index into ``simulated`` of the direction nearest to each of ``d`` (on the circle); -1 where it is
    farther than half of ``sector_deg``."""
    sim = np.asarray(simulated, dtype=np.float64)
    diff = np.abs((np.asarray(d, dtype=np.float64)[:, None] - sim[None] + 180.0) % 360.0 - 180.0)
    idx = diff.argmin(1)
    return np.where(diff[np.arange(len(idx)), idx] <= sector_deg / 2 + 1e-9, idx, -1)


def wind_climate(directions, speeds, simulated, cfg: ComfortConfig) -> dict[float, tuple[float, Weibull]]:
    """Per simulated direction: (A_θ, its Weibull), from the station's records in its sector; A_θ is the
    sector's share of all records, so the records of directions not simulated count as calm."""
    idx = nearest_direction(directions, simulated, cfg.sector_deg)
    out = {}
    for j, theta in enumerate(simulated):
        v = speeds[idx == j]
        if len(v) < cfg.min_records:
            continue
        out[float(theta)] = (len(v) / len(speeds), fit_weibull(v, location=cfg.location))
    if not out:
        raise InputDataError(f"no simulated direction has {cfg.min_records} station records")
    return out


def exceedance(ratios: dict[float, np.ndarray], climate: dict, v: float) -> np.ndarray:
    """P(V_ped > v) at every point (eq. 20 summed over the directions); ``ratios[θ]`` [P]."""
    total = None
    for theta, (a, w) in climate.items():
        r = np.maximum(np.asarray(ratios[theta], dtype=np.float64), 1e-9)
        p = a * w.exceedance(v / r)
        total = p if total is None else total + p
    return total


def categories(ratios: dict[float, np.ndarray], climate: dict, cfg: ComfortConfig) -> dict:
    """Per point: the exceedance probabilities the criteria need, and the category."""
    if cfg.criteria == "nen8100":
        p5, p15 = exceedance(ratios, climate, 5.0), exceedance(ratios, climate, 15.0)
        cls = np.array([next((c for c, lim in NEN_CLASSES if p < lim), "E") for p in p5])
        danger = np.where(p15 > 0.003, "dangerous", np.where(p15 > 0.0005, "limited risk", "none"))
        return {"p_5": p5, "p_15": p15, "category": cls, "danger": danger}
    if cfg.criteria == "lawson":
        p = {v: exceedance(ratios, climate, v) for v in [v for _, v in LAWSON_CLASSES] + [15.0, 20.0]}
        cls = np.full(len(p[4.0]), "E", dtype=object)
        for name, v in reversed(LAWSON_CLASSES):      # the calmest class whose speed holds wins
            cls[p[v] <= LAWSON_COMFORT_P] = name
        safety = np.full(len(cls), "safe", dtype=object)
        for v, label in reversed(LAWSON_SAFETY):      # 20 m/s overrides 15 m/s
            safety[p[v] > LAWSON_SAFETY_P] = label
        return {**{f"p_{v:g}": q for v, q in p.items()}, "category": cls.astype(str), "safety": safety.astype(str)}
    n = PER_YEAR[cfg.records]
    speeds = sorted({v for t in TABLE4.values() for v in t})
    times = {v: exceedance(ratios, climate, v) * n for v in speeds}
    cat = np.full(len(next(iter(times.values()))), "V", dtype=object)
    for name in reversed(list(TABLE4)):          # the best category whose three conditions hold wins
        ok = np.all([times[v] <= lim for v, lim in zip(TABLE4[name], TABLE4_TIMES)], axis=0)
        cat[ok] = name
    return {**{f"times_per_year_{v:g}": t for v, t in times.items()}, "category": cat.astype(str)}


def comfort(cfd_dir, station, out_dir, cfg: ComfortConfig = ComfortConfig(), *, ortho=None) -> dict:
    """Comfort at the monitoring points of the solved cases of ``cfd_dir`` (the cfd stage's folder) under the
    station's wind climate: ``comfort.csv`` (per point: position, ratio per direction, what the criteria
    need, category), ``comfort.json`` (the climate, the paper's Table 5, and the categories' counts) and
    ``comfort.png`` (the points by category over the buildings, or over the orthophoto ``ortho``: a GeoTIFF in
    the cases' CRS)."""
    cfd_dir, out_dir = pathlib.Path(cfd_dir), pathlib.Path(out_dir)
    run = read_cfd_run(cfd_dir)
    cases, run_buildings = run["cases"], run["buildings"]
    ratios, world = {}, None
    for c in cases:
        case = cfd_dir / c["case"]
        res = json.loads((case / "results.json").read_text())
        pts = np.asarray(json.loads((case / "case.json").read_text())["probes_world"])
        if world is None:
            world = pts
        # the same points in plan; on terrain each direction's mesh sets their heights a little apart
        elif pts.shape != world.shape or not np.allclose(pts[:, :2], world[:, :2], atol=1e-3):
            raise InputDataError(f"{case}: its monitoring points differ from the other directions' (write the "
                                 f"cases again with one gsrecon version)")
        ratios[float(c["direction_deg"])] = np.asarray(res["ratios"])
    d, s = read_station(station)
    climate = wind_climate(d, s, list(ratios), cfg)
    dropped = sorted(set(ratios) - set(climate))
    cats = categories({t: ratios[t] for t in climate}, climate, cfg)
    cols = ["point", "x", "y", "z"] + [f"ratio_{t:g}" for t in sorted(ratios)] + list(cats)
    with atomic_path(out_dir / "comfort.csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for i, p in enumerate(world):
                row = [i, *(f"{v:.3f}" for v in p), *(f"{ratios[t][i]:.4f}" for t in sorted(ratios))]
                row += [f"{cats[k][i]:.6g}" if np.issubdtype(np.asarray(cats[k]).dtype, np.number) else cats[k][i]
                        for k in cats]
                w.writerow(row)
    idx = nearest_direction(d, list(ratios), cfg.sector_deg)
    table5 = [{"direction_deg": t, "mean_speed_ms": float(s[idx == list(ratios).index(t)].mean()),
               "A": a, "c": w.c, "k": w.k, "mu": w.mu} for t, (a, w) in climate.items()]
    _picture(run_buildings, world, cats["category"], out_dir / "comfort.png", ortho)
    names, counts = np.unique(cats["category"], return_counts=True)
    info = {"station": str(station), "records": int(len(s)), "config": dataclasses.asdict(cfg),
            "climate": table5, "directions_without_records": dropped,
            "share_of_records_simulated": float(sum(a for a, _ in climate.values())),
            "categories": {str(n): int(c) for n, c in zip(names, counts)}, "points": int(len(world))}
    write_json(out_dir / "comfort.json", info)
    return info


def _picture(buildings, world: np.ndarray, categories, path, ortho=None) -> None:
    """``comfort.png``: the points by category over the buildings' footprints (2 m cells, 4 px each), and
    over the orthophoto ``ortho`` where one is given."""
    geom = load_geometry(buildings)
    foot = footprints(geom.meshes)
    xy = world[:, :2]
    allx = np.concatenate([xy] + [np.asarray(f.exterior.coords) for f in foot])
    lo, hi = allx.min(0) - 5, allx.max(0) + 5
    grid = RasterGrid.covering(lo[0], lo[1], hi[0], hi[1], 2.0)
    comfort_picture(xy, categories, grid, path, footprints=foot,
                    background=read_raster(ortho) if ortho is not None else None)
