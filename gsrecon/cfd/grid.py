"""``gsrecon cfd-grid``: the wind at pedestrian level on a raster, by ordinary kriging (pykrige) of the
pedestrian-level cells (each case's ``sample.csv``: the cell-centre speeds ``probe_height_m`` above the
ground faces of the densified zone; a case without one, the monitoring points), as the splatting paper does
for its web map.

The variogram model is chosen among ``models`` by leave-one-out: each point is predicted from all the others
(the variogram fitted again without it), and the model of the smallest RMSE is used on the whole raster.
Linear interpolation (scipy's Delaunay ``LinearNDInterpolator``) is scored by the same leave-one-out for
comparison; points outside the others' hull have no linear prediction and are left out of its score. The
raster follows the package convention (:class:`gsrecon.core.frames.RasterGrid`), north up, in the case's CRS;
cells beyond the monitoring zone or inside a building are nodata.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import shapely
from scipy.spatial import cKDTree
from pyproj import CRS

from gsrecon.cfd.geometry import footprints, load_geometry
from gsrecon.cfd.pictures import ratio_picture
from gsrecon.cfd.run import read_sample, solved_case
from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.rasters import write_geotiff

MODELS = ("linear", "power", "gaussian", "spherical", "exponential")


@dataclasses.dataclass(frozen=True)
class GridConfig:
    gsd_m: float = 2.0
    models: tuple[str, ...] = MODELS    # variogram models tried (leave-one-out picks one)
    nlags: int = 6

    def __post_init__(self):
        if self.gsd_m <= 0:
            raise ConfigError(f"grid.gsd_m must be > 0, got {self.gsd_m}")
        bad = [m for m in self.models if m not in MODELS]
        if bad or not self.models:
            raise ConfigError(f"grid.models: unknown {bad} (choose from {', '.join(MODELS)})")


def _krige(xy, v, model: str, nlags: int):
    from pykrige.ok import OrdinaryKriging

    return OrdinaryKriging(xy[:, 0], xy[:, 1], v, variogram_model=model, nlags=nlags, verbose=False,
                           enable_plotting=False)


LOCAL_FROM = 400            # beyond this many points: the variogram fitted once, kriging from neighbours
NEIGHBOURS = 48            # the points a local prediction uses


def local_kriging(ok, xy: np.ndarray, v: np.ndarray, targets: np.ndarray, k: int = NEIGHBOURS, *,
                  leave_out_self: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ordinary kriging at ``targets`` [M, 2] from the ``k`` nearest of the points ``xy`` (values ``v``), with
    the variogram ``ok`` fitted (a pykrige ``OrdinaryKriging``); ``leave_out_self``: the targets are the
    points themselves, each predicted without itself (leave-one-out). Returns (values, variances). With
    ``k`` = all the points it is pykrige's own ordinary kriging (tested)."""
    tree = cKDTree(xy)
    k = min(k, len(v) - (1 if leave_out_self else 0))
    _, idx = tree.query(targets, k=k + 1 if leave_out_self else k)
    idx = np.atleast_2d(idx)
    if leave_out_self:
        idx = idx[:, 1:]
    gamma = lambda h: ok.variogram_function(ok.variogram_model_parameters, h)   # noqa: E731
    out, var = np.empty(len(targets)), np.empty(len(targets))
    for start in range(0, len(targets), 2048):             # batches of [B, k + 1, k + 1] systems
        nb = idx[start:start + 2048]
        p = xy[nb]                                            # [B, k, 2]
        a = np.ones((len(nb), k + 1, k + 1))
        a[:, :k, :k] = gamma(np.linalg.norm(p[:, :, None] - p[:, None], axis=-1))
        a[:, np.arange(k), np.arange(k)] = 0.0                # γ(0) = 0 (a nugget only between distinct points)
        a[:, k, k] = 0.0
        b = np.ones((len(nb), k + 1))
        b[:, :k] = gamma(np.linalg.norm(p - targets[start:start + 2048, None], axis=-1))
        w = np.linalg.solve(a, b[..., None])[..., 0]
        out[start:start + 2048] = (w[:, :k] * v[nb]).sum(axis=1)
        var[start:start + 2048] = (w * b).sum(axis=1)
    return out, var


def loo_kriging(xy: np.ndarray, v: np.ndarray, model: str, nlags: int = 6) -> np.ndarray:
    """Leave-one-out predictions of ordinary kriging with ``model``: the variogram fitted again without each
    point, or, beyond :data:`LOCAL_FROM` points, fitted once and each point predicted from its
    :data:`NEIGHBOURS` nearest others (:func:`local_kriging`)."""
    if len(v) > LOCAL_FROM:
        return local_kriging(_krige(xy, v, model, nlags), xy, v, xy, leave_out_self=True)[0]
    out = np.empty(len(v))
    keep = np.ones(len(v), bool)
    for i in range(len(v)):
        keep[i] = False
        ok = _krige(xy[keep], v[keep], model, nlags)
        z, _ = ok.execute("points", xy[i:i + 1, 0], xy[i:i + 1, 1])
        out[i] = float(np.asarray(z)[0])
        keep[i] = True
    return out


LINEAR_NEIGHBOURS = 24     # the points a local leave-one-out triangulation holds


def loo_linear(xy: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Leave-one-out predictions of linear interpolation (NaN outside the others' hull): the others
    triangulated again without each point, or, beyond :data:`LOCAL_FROM` points, only its
    :data:`LINEAR_NEIGHBOURS` nearest others (the triangles that fill its place lie among them)."""
    from scipy.interpolate import LinearNDInterpolator

    if len(v) > LOCAL_FROM:
        _, idx = cKDTree(xy).query(xy, k=LINEAR_NEIGHBOURS + 1)
        return np.array([float(LinearNDInterpolator(xy[nb[1:]], v[nb[1:]])(xy[i:i + 1])[0])
                         for i, nb in enumerate(idx)])
    out = np.empty(len(v))
    keep = np.ones(len(v), bool)
    for i in range(len(v)):
        keep[i] = False
        out[i] = float(LinearNDInterpolator(xy[keep], v[keep])(xy[i:i + 1])[0])
        keep[i] = True
    return out


def _scores(pred: np.ndarray, v: np.ndarray) -> dict:
    ok = np.isfinite(pred)
    e = pred[ok] - v[ok]
    return {"n": int(ok.sum()), "rmse": float(np.sqrt(np.mean(e ** 2))) if ok.any() else None,
            "mae": float(np.mean(np.abs(e))) if ok.any() else None}


@dataclasses.dataclass
class WindGrid:
    grid: RasterGrid
    values: np.ndarray          # [H, W] float32, NaN off the zone
    variance: np.ndarray        # [H, W] kriging variance
    model: str
    parameters: list
    loo: dict                   # model -> scores, and "linear"


def wind_grid(xy, values, cfg: GridConfig = GridConfig(), *, valid=None) -> WindGrid:
    """Krige ``values`` at points ``xy`` [P, 2] (world x, y) onto a raster covering them; ``valid(x, y)``
    (arrays of cell centres) -> bool says which cells get a value."""
    xy = np.asarray(xy, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) != len(v):
        raise InputDataError(f"kriging needs [P, 2] points and P values, got {list(xy.shape)} and {len(v)}")
    if len(v) < 10:
        raise InputDataError(f"kriging needs at least 10 monitoring points, got {len(v)}")
    if not np.isfinite(v).all():
        raise InputDataError("kriging: the values hold NaN or inf")
    loo = {m: _scores(loo_kriging(xy, v, m, cfg.nlags), v) for m in cfg.models}
    best = min(loo, key=lambda m: loo[m]["rmse"] if loo[m]["rmse"] is not None else math.inf)
    loo["linear_interpolation"] = _scores(loo_linear(xy, v), v)
    lo, hi = xy.min(0), xy.max(0)
    grid = RasterGrid.covering(lo[0], lo[1], hi[0], hi[1], cfg.gsd_m)
    X, Y = grid.centres()
    on = np.ones(X.shape, bool) if valid is None else np.asarray(valid(X, Y), bool)
    ok = _krige(xy, v, best, cfg.nlags)
    if len(v) > LOCAL_FROM:
        z, s2 = local_kriging(ok, xy, v, np.column_stack([X[on], Y[on]]))
    else:
        z, s2 = ok.execute("points", X[on], Y[on])
    values_r = np.full(X.shape, np.nan, np.float32)
    var_r = np.full(X.shape, np.nan, np.float32)
    values_r[on] = np.asarray(z, dtype=np.float32)
    var_r[on] = np.asarray(s2, dtype=np.float32)
    params = [float(p) for p in np.atleast_1d(ok.variogram_model_parameters)]
    return WindGrid(grid, values_r, var_r, best, params, loo)


def ratio_rasters(cfd_dir, cases: list[dict], buildings, out, cfg: GridConfig = GridConfig()) -> list[dict]:
    """The kriged speed-ratio raster of each solved case of ``cases`` (rows of ``cfd.json``) of the cfd folder
    ``cfd_dir`` around ``buildings`` (the solids the cases were made of), in ``out`` as ``ratio_DDD.tif`` (GeoTIFF in the case's CRS, NaN off the monitoring zone and
    in the buildings) and ``ratio_DDD.png``; returns a row per raster (model, variogram, leave-one-out)."""
    cfd_dir, out = pathlib.Path(cfd_dir), pathlib.Path(out)
    foot = shapely.union_all(footprints(load_geometry(buildings).meshes))
    rows = []
    for c in cases:
        info, res = solved_case(cfd_dir / c["case"])
        sample = read_sample(cfd_dir / c["case"])
        if sample is not None and len(sample) >= 10:      # the pedestrian-level cells
            xy, ratios, source = sample[:, :2], sample[:, 4], "pedestrian-level cells"
        else:
            xy, ratios, source = np.asarray(info["probes_world"])[:, :2], res["ratios"], "monitoring points"
        zone = shapely.Point(*info["origin"][:2]).buffer(info["domain"]["radius_m"])
        area = zone.difference(foot)
        g = wind_grid(xy, ratios, cfg, valid=lambda x, y: shapely.contains_xy(area, x, y))
        crs = CRS.from_wkt(info["crs_wkt"]) if info.get("crs_wkt") else None
        name = f"ratio_{c['case'].split('_')[-1]}.tif"
        write_geotiff(out / name, g.values, g.grid, crs=crs, nodata=float("nan"))
        ratio_picture(g.values, out / name.replace(".tif", ".png"))
        rows.append({"direction_deg": c["direction_deg"], "raster": name, "points": int(len(ratios)),
                     "source": source, "model": g.model, "parameters": g.parameters, "loo": g.loo})
    return rows
