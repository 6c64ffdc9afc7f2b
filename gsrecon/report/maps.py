"""The report's top views, each written only where its data is in the run folder: the orthophoto with the
tree mask, the DSM and DTM hillshades, the ground classes (and, against a truth, the filter's errors), the
footprints by LoD and status over the orthophoto, and the wind-speed ratios at the CFD monitoring points."""

from __future__ import annotations

import csv
import json
import pathlib

import matplotlib
import matplotlib.colors
import matplotlib.ticker
import numpy as np

from gsrecon.core.io.clouds import read_cloud
from gsrecon.core.io.rasters import read_raster
from gsrecon.core.run_folder import RunFolder
from gsrecon.report.plot import Figure, as_rgb, extent, hillshade, new_figure, polygon_rings, save, thin

MAX_POINTS = 300_000       # points drawn in a top view
LOD_COLOURS = {"2.2": "#1f77b4", "1.3": "#17becf", "1.2": "#ff7f0e", None: "#d62728"}


def _raster(path):
    return read_raster(path) if path is not None else None


def _background(ax, rf: RunFolder) -> bool:
    """The orthophoto under a map, where the run has one; returns whether it drew one."""
    path = rf.orthophoto()
    if path is None:
        return False
    r = read_raster(path)
    img, _ = thin(r.array)
    ax.imshow(as_rgb(img), extent=extent(r.grid), interpolation="nearest")
    return True


def _finish(ax, title: str) -> None:
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")      # projected coordinates as they are
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(5))
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(6))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)


def ortho_trees(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    mask_path, ortho = rf.file("segment", "trees.tif"), rf.orthophoto()
    if mask_path is None or ortho is None:
        return []
    mask = read_raster(mask_path)
    fig, ax = new_figure(9, 8)
    _background(ax, rf)
    m, _ = thin(mask.array if mask.array.ndim == 2 else mask.array[..., 0])
    overlay = np.zeros((*m.shape, 4), dtype=np.float32)
    overlay[m > 0] = (0.1, 1.0, 0.1, 0.55)
    ax.imshow(overlay, extent=extent(mask.grid), interpolation="nearest")
    share = rf.summary("segment").get("tree_fraction")
    _finish(ax, "orthophoto and tree mask")
    name = save(fig, out, "ortho_trees")
    return [Figure("Orthophoto and trees", name, "Orthophoto with the tree mask",
                   f"The segmented trees (green) over {ortho.name}"
                   + (f"; trees cover {100 * share:.1f} % of it." if isinstance(share, (int, float)) else "."))]


def hillshades(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    figs = []
    sources = [("export", "dsm.tif", "DSM of the fitted scene")] + \
              [(s, rel, f"{rel[:3].upper()} of the {s} step") for s in rf.steps if s != "export"
               for rel in ("dsm.tif", "dtm.tif") if rf.file(s, rel)]
    for step, rel, what in sources:
        path = rf.file(step, rel)
        if path is None:
            continue
        r = read_raster(path)
        z = r.array.astype(np.float64)
        if r.valid is not None:
            z = np.where(r.valid, z, np.nan)
        z, k = thin(z)
        if not np.isfinite(z).any():
            continue
        fig, ax = new_figure(9, 8)
        ax.imshow(hillshade(z, r.grid.gsd_m * k), cmap="gray", extent=extent(r.grid), interpolation="nearest")
        lo, hi = np.nanpercentile(z, 1), np.nanpercentile(z, 99)
        im = ax.imshow(z, cmap="terrain", alpha=0.35, vmin=lo, vmax=hi, extent=extent(r.grid))
        fig.colorbar(im, ax=ax, shrink=0.7, label="height (m)")
        _finish(ax, what)
        name = save(fig, out, f"hillshade_{step}_{rel[:3]}")
        figs.append(Figure("Surface", name, f"{what}: hillshade",
                           f"{step}/{rel}: {r.grid.width}x{r.grid.height} px at {r.grid.gsd_m:g} m, heights "
                           f"{lo:.1f} to {hi:.1f} m (1st to 99th percentile)."))
    return figs


def _sample(n: int) -> np.ndarray:
    return np.random.default_rng(0).choice(n, MAX_POINTS, replace=False) if n > MAX_POINTS else np.arange(n)


# the ground stage's classes in every picture of them: ground brown, low vegetation green, low noise magenta,
# the rest grey
CLASS_COLOURS = {2: (0.63, 0.42, 0.22), 3: (0.1, 0.75, 0.15), 7: (0.9, 0.1, 0.9)}
OTHER_COLOUR = (0.55, 0.6, 0.65)


def class_colours(cls: np.ndarray) -> np.ndarray:
    """[N, 3] colours of ASPRS classes ``cls`` (:data:`CLASS_COLOURS`)."""
    table = np.array([CLASS_COLOURS.get(c, OTHER_COLOUR) for c in range(256)])
    return table[np.asarray(cls, dtype=np.uint8)]


def ground_classes(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    figs = []
    for step, path in rf.each("ground.las"):
        cloud = read_cloud(path)
        cls = cloud.fields.get("classification")
        if cls is None:
            continue
        idx = _sample(len(cloud))
        xy, c = cloud.xyz[idx, :2], cls[idx]
        fig, ax = new_figure(9, 8)
        ax.scatter(xy[:, 0], xy[:, 1], s=1.0, c=class_colours(c), marker=".", linewidths=0, rasterized=True)
        _finish(ax, f"ground classes ({step})")
        name = save(fig, out, f"ground_{step}")
        s = rf.summary(step)
        figs.append(Figure("Ground", name, f"Ground classes of the {step} step",
                           f"Brown: ground ({s.get('ground')} of {s.get('points')} points), green: low vegetation "
                           f"({int((cls == 3).sum())}), magenta: low noise, grey: the rest; {len(idx)} points drawn."))
        figs += _ground_errors(rf, step, cloud, out)
    return figs


def _ground_errors(rf: RunFolder, step: str, cloud, out: pathlib.Path) -> list[Figure]:
    """Against a truth (the step was scored: ``metrics.json``), the filter's errors on the source's classes."""
    metrics = rf.json(step, "metrics.json")
    source = rf.locate(rf.summary(step).get("source"))
    if metrics is None or source is None:
        return []
    truth = read_cloud(source).fields.get("classification")
    if truth is None or len(truth) != len(cloud):
        return []
    pred, true = cloud.fields["classification"] == 2, truth == 2
    idx = _sample(len(cloud))
    err = np.full(len(idx), 0)
    err[true[idx] & ~pred[idx]] = 1          # type I: ground taken for an object
    err[~true[idx] & pred[idx]] = 2          # type II: an object taken for ground
    palette = np.array([[0.82, 0.82, 0.82], [0.85, 0.1, 0.1], [0.1, 0.3, 0.9]])
    fig, ax = new_figure(9, 8)
    xy = cloud.xyz[idx, :2]
    for k, size in ((0, 1.0), (1, 6.0), (2, 6.0)):       # the errors drawn larger, over the rest
        sel = err == k
        ax.scatter(xy[sel, 0], xy[sel, 1], s=size, c=palette[k][None], marker=".", linewidths=0, rasterized=True)
    _finish(ax, f"ground filter errors ({step})")
    name = save(fig, out, f"ground_errors_{step}")
    return [Figure("Ground", name, f"Ground filter errors of the {step} step",
                   f"Red: type I (ground taken for an object, {100 * metrics['type1']:.2f} %), blue: type II (an "
                   f"object taken for ground, {100 * metrics['type2']:.2f} %); total error "
                   f"{100 * metrics['total']:.2f} % against the classes of {source.name}.")]


def read_footprints_geojson(path) -> list[tuple[dict, object]]:
    """(properties, shapely geometry) of each footprint a buildings step wrote."""
    import shapely.geometry

    doc = json.loads(pathlib.Path(path).read_text())
    return [(f.get("properties") or {}, shapely.geometry.shape(f["geometry"])) for f in doc.get("features", [])
            if f.get("geometry")]


def footprints(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    figs = []
    for step, path in rf.each("footprints.geojson"):
        fps = read_footprints_geojson(path)
        fig, ax = new_figure(9, 8)
        under = _background(ax, rf)
        for props, geom in fps:
            colour = LOD_COLOURS.get(props.get("lod") if props.get("model") else None, "#d62728")
            for ring in polygon_rings(geom):
                ax.fill(ring[:, 0], ring[:, 1], facecolor=(*matplotlib.colors.to_rgb(colour), 0.18), edgecolor=colour,
                        linewidth=2.0)
            if not props.get("model"):
                c = geom.representative_point()
                ax.annotate(str(props.get("id", "")), (c.x, c.y), color="#d62728", fontsize=7, ha="center")
        for lod, colour in LOD_COLOURS.items():
            ax.plot([], [], "s", color=colour, label=f"LoD{lod}" if lod else "no model")
        ax.legend(loc="upper right", fontsize=8)
        _finish(ax, f"footprints ({step})")
        name = save(fig, out, f"footprints_{step}")
        no_model = sum(not p.get("model") for p, _ in fps)
        figs.append(Figure("Buildings", name, f"Footprints of the {step} step by LoD and status",
                           f"{len(fps)} footprints{' over the orthophoto' if under else ''}: blue LoD2.2, cyan "
                           f"LoD1.3, orange LoD1.2, red without a model ({no_model}, labelled; the table gives "
                           f"the reason)."))
    return figs


def read_results_csv(path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("x", "y", "ratio")} if rows else {}


def wind(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    cfd = rf.json("cfd", "cfd.json")
    if cfd is None:
        return []
    buildings = rf.locate(cfd.get("buildings"))
    fps = read_footprints_geojson(buildings.parent / "footprints.geojson") \
        if buildings is not None and (buildings.parent / "footprints.geojson").is_file() else []
    figs = []
    for case in cfd.get("cases", []):
        path = rf.file("cfd", f"{case['case']}/results.csv")
        res = read_results_csv(path) if path is not None else {}
        if not res:
            continue
        fig, ax = new_figure(9, 8)
        under = _background(ax, rf)
        raster = rf.file("cfd", f"ratio_{case['case'].split('_')[-1]}.tif")
        if raster is not None:             # the kriged raster under the points
            r = read_raster(raster)
            ax.imshow(np.asarray(r.array, float), cmap="viridis", vmin=0, vmax=1.5, extent=extent(r.grid),
                      interpolation="nearest", alpha=0.6 if under else 0.85)
        _footprint_shapes(ax, fps, filled=not under)
        few = len(res["x"]) <= 400           # many points: small dots, the raster shows through
        sc = ax.scatter(res["x"], res["y"], c=res["ratio"], cmap="viridis", vmin=0, vmax=1.5, s=30 if few else 6,
                        edgecolors="white" if few else "none", linewidths=0.5)
        fig.colorbar(sc, ax=ax, shrink=0.7, label="wind-speed ratio V / V_ref")
        d = float(case["direction_deg"])
        _arrow(ax, d)
        _finish(ax, f"wind from {d:g} deg")
        name = save(fig, out, f"wind_{case['case']}")
        figs.append(Figure("Wind", name, f"Wind-speed ratio, wind from {d:g} deg",
                           f"{case['case']}: speed ratio at pedestrian height at {len(res['x'])} monitoring points "
                           f"(median {np.median(res['ratio']):.3f}, max {res['ratio'].max():.3f}); "
                           f"{case.get('cells')} cells, converged: {case.get('converged')}"
                           + ("; under them the kriged raster" if raster is not None else "")
                           + (", over the orthophoto." if under else ".")))
    figs += _comfort(rf, fps, out)
    return figs


COMFORT_ORDER = ("I", "II", "III", "IV", "V", "A", "B", "C", "D", "E")    # Table 4 / NEN 8100, calm to windy


def _comfort(rf: RunFolder, fps, out: pathlib.Path) -> list[Figure]:
    """The comfort category at each monitoring point (``cfd/comfort/comfort.csv``) over the footprints."""
    path = rf.file("cfd", "comfort/comfort.csv")
    if path is None:
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return []
    info = rf.json("cfd", "comfort/comfort.json") or {}
    x, y = np.array([float(r["x"]) for r in rows]), np.array([float(r["y"]) for r in rows])
    cats = np.array([r["category"] for r in rows])
    used = [c for c in COMFORT_ORDER if c in set(cats)]
    ramp = matplotlib.colormaps["RdYlGn_r"]
    fig, ax = new_figure(9, 8)
    under = _background(ax, rf)
    _footprint_shapes(ax, fps, filled=not under)
    for c in used:
        rank = COMFORT_ORDER.index(c) % 5
        sel = cats == c
        ax.scatter(x[sel], y[sel], color=ramp(0.1 + 0.2 * rank), s=30, edgecolors="black", linewidths=0.4,
                   label=f"{c} ({sel.sum()})")
    ax.legend(title="category", fontsize=8)
    _finish(ax, "pedestrian comfort")
    name = save(fig, out, "comfort")
    share = info.get("share_of_records_simulated")
    return [Figure("Wind", name, "Pedestrian comfort at the monitoring points",
                   f"Categories under the station's wind climate ({info.get('config', {}).get('criteria', '')}); "
                   + (f"the simulated directions hold {100 * share:.0f} % of its records." if share is not None
                      else ""))]


def _footprint_shapes(ax, fps, *, filled: bool = True) -> None:
    """The footprints: grey blocks, or (over an orthophoto) their outlines."""
    for _, geom in fps:
        for ring in polygon_rings(geom):
            ax.fill(ring[:, 0], ring[:, 1], facecolor="#444444" if filled else "none", edgecolor="black",
                    linewidth=0.6 if filled else 1.2)


def _arrow(ax, direction_deg: float) -> None:
    """An arrow in the map's corner pointing where a wind from ``direction_deg`` (meteorological) blows."""
    t = np.radians(direction_deg)
    dx, dy = -np.sin(t), -np.cos(t)
    ax.annotate("", xy=(0.1 + 0.06 * dx, 0.9 + 0.06 * dy), xytext=(0.1 - 0.06 * dx, 0.9 - 0.06 * dy),
                xycoords="axes fraction", arrowprops={"arrowstyle": "->", "color": "crimson", "lw": 2})
