"""The report's plots and renders, each written only where its data is in the run folder: the LoD2.2 models
rendered (matplotlib 3D, no display), the held-out views of the fit, and the figures against a truth
(cloud accuracy/completeness histograms and the F-score over the threshold, IoU and roof F1 per building,
the tree mask's scores)."""

from __future__ import annotations

import pathlib

import numpy as np

from gsrecon.core.io.cityjson import face_normal, read_cityjson
from gsrecon.core.io.rasters import read_image
from gsrecon.core.run_folder import RunFolder
from gsrecon.report.plot import SEMANTIC_RGB, Figure, new_figure, save

MAX_FACES = 20_000         # faces of the 3D render; beyond, the largest buildings only


def _polygons(solids):
    """(polygon [K, 3], RGB shaded by its normal) of every outer ring of ``solids``."""
    light = np.array([-0.4, -0.5, 0.77])
    light /= np.linalg.norm(light)
    polys, colours = [], []
    for b in solids:
        for face, sem in zip(b.faces, b.semantics):
            ring = b.vertices[face[0]]
            n = face_normal(ring)
            base = np.array(SEMANTIC_RGB.get(sem, (0.6, 0.6, 0.6)))
            polys.append(ring)
            colours.append(np.clip(base * (0.55 + 0.45 * abs(float(n @ light))), 0, 1))
    return polys, colours


def models(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    figs = []
    for step, path in rf.each("buildings.city.json"):
        solids = read_cityjson(path)
        if not solids:
            continue
        solids.sort(key=lambda b: -np.ptp(b.vertices[:, :2], axis=0).prod())
        shown, faces = [], 0
        for b in solids:
            if faces + len(b.faces) > MAX_FACES and shown:
                break
            shown.append(b)
            faces += len(b.faces)
        polys, colours = _polygons(shown)
        v = np.concatenate([b.vertices for b in shown])
        lo, hi = v.min(axis=0), v.max(axis=0)
        fig = new_figure(14, 6.5)[0]
        fig.clf()
        for i, azim in enumerate((-60, 120)):
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=(0, 0, 0, 0.35),
                                                 linewidths=0.3), autolim=False)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
            ax.view_init(elev=32, azim=azim)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_zlabel("z (m)")
        lods = sorted({b.lod for b in shown})
        name = save(fig, out, f"models_{step}")
        more = f" (the {len(shown)} largest of {len(solids)})" if len(shown) < len(solids) else ""
        figs.append(Figure("Buildings", name, f"The building models of the {step} step",
                           f"{len(shown)} solids{more}, LoD {', '.join(lods)}, seen from the south-west and the "
                           f"north-east: roofs red, walls white, ground surfaces grey."))
    return figs


def cloud_eval(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    figs = []
    for step, m in rf.each_json("metrics.json", "histogram"):
        h, c = m["histogram"], m["curve"]
        edges = np.asarray(h["edges_m"])
        fig, (a1, a2) = new_figure(13, 4.5, ncols=2)
        w = np.diff(edges)
        for key, colour, mean in (("accuracy", "#1f77b4", m["accuracy_mean_m"]),
                                  ("completeness", "#ff7f0e", m["completeness_mean_m"])):
            counts = np.asarray(h[key], dtype=float)
            a1.step(edges[:-1] + w / 2, counts / max(counts.sum(), 1), where="mid", color=colour,
                    label=f"{key} (mean {mean:.3f} m)")
        a1.set_xlabel(f"distance (m); the last bin: {edges[-2]:g} m and beyond")
        a1.set_ylabel("share of points")
        a1.legend()
        a1.set_title("distances to the truth")
        t = np.asarray(c["threshold_m"])
        for key, style in (("precision", "--"), ("recall", ":"), ("fscore", "-")):
            a2.plot(t, c[key], style, label=key)
        for thr, f in m.get("fscore", {}).items():
            a2.plot([float(thr)], [f], "ko", ms=4)
            a2.annotate(f"F({thr} m) = {f:.3f}", (float(thr), f), textcoords="offset points", xytext=(6, -12),
                        fontsize=8)
        a2.set_xlabel("threshold (m)")
        a2.set_ylim(0, 1.02)
        a2.legend(loc="lower right")
        a2.set_title("precision, recall and F-score")
        name = save(fig, out, f"cloud_eval_{step}")
        figs.append(Figure("Evaluation", name, f"The {step} cloud against the truth",
                           f"{m['n_pred']} points against {m['n_ref']} of {m.get('reference', 'the truth')}: "
                           f"accuracy {m['accuracy_mean_m']:.3f} m, completeness {m['completeness_mean_m']:.3f} m "
                           f"(means)."))
    return figs


def buildings_eval(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    figs = []
    for step, m in rf.each_json("metrics.json", "buildings"):
        rows = m["buildings"]
        names = [r["gt"] for r in rows]
        x = np.arange(len(rows))
        fig, ax = new_figure(max(6, 0.5 * len(rows) + 2), 4)
        iou = [r.get("iou") or 0 for r in rows]
        f1 = [r.get("f1") or 0 for r in rows]
        ax.bar(x - 0.2, iou, 0.4, label=f"footprint IoU (mean {m['mean_footprint_iou']:.3f})")
        ax.bar(x + 0.2, f1, 0.4, label=f"roof-plane F1 (all planes {m['planes']['f1']:.3f})")
        ax.set_xticks(x, names, rotation=60, fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.legend(loc="lower right", fontsize=8)
        ax.set_title(f"buildings of the {step} step against the truth")
        name = save(fig, out, f"buildings_eval_{step}")
        missed = sum(r.get("pred") is None for r in rows)
        figs.append(Figure("Evaluation", name, f"IoU and roof F1 per building ({step})",
                           f"{len(rows)} true buildings, {missed} without a matching model."))
    return figs


def segment_eval(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    m = rf.json("segment", "metrics.json")
    keys = ("dice", "iou", "precision", "recall", "accuracy")
    if not m or not all(isinstance(m.get(k), (int, float)) for k in keys):
        return []
    fig, ax = new_figure(6, 3.5)
    ax.bar(keys, [m[k] for k in keys], color="#2ca02c")
    for i, k in enumerate(keys):
        ax.annotate(f"{m[k]:.3f}", (i, m[k]), ha="center", xytext=(0, 3), textcoords="offset points")
    ax.set_ylim(0, 1.1)
    ax.set_title("tree mask against the truth")
    name = save(fig, out, "segment_eval")
    src = "the orthophoto rendered from the fitted scene" if m.get("rendered") else "the given orthophoto"
    return [Figure("Evaluation", name, "Tree mask against the true mask",
                   f"On {src}, {100 * m.get('scored_share', 1):.0f} % of it scored; trees are "
                   f"{100 * m.get('positive_share_gt', 0):.1f} % of the truth and "
                   f"{100 * m.get('positive_share_pred', 0):.1f} % of the mask.")]


def fit_views(rf: RunFolder, out: pathlib.Path) -> list[Figure]:
    fit = rf.json("fit", "fit.json")
    if not fit:
        return []
    figs = []
    views = (rf.summary("fit").get("scene_test") or {}).get("views") or []
    if views:
        fig, ax = new_figure(max(6, 0.45 * len(views) + 2), 3.8)
        psnr = [v["psnr_db"] for v in views]
        ax.bar(range(len(views)), psnr, color="#9467bd")
        ax.axhline(np.mean(psnr), color="k", lw=0.8, ls="--")
        ax.set_xticks(range(len(views)), [v["name"] for v in views], rotation=60, fontsize=7)
        ax.set_ylabel("PSNR (dB)")
        ax.set_title("held-out views")
        name = save(fig, out, "fit_psnr")
        figs.append(Figure("Fit", name, "Held-out PSNR per view",
                           f"{len(views)} views never trained on: mean {np.mean(psnr):.2f} dB, SSIM "
                           f"{rf.summary('fit').get('test_ssim', float('nan')):.3f}."))
    pairs = sorted((rf.root / "fit" / "test_views").glob("*_render.png"))
    for render in pairs[:2]:
        true = render.with_name(render.name.replace("_render.png", "_true.png"))
        if not true.is_file():
            continue
        fig, (a1, a2) = new_figure(12, 4.8, ncols=2)
        a1.imshow(read_image(render))
        a1.set_title("rendered")
        a2.imshow(read_image(true))
        a2.set_title("photo")
        for a in (a1, a2):
            a.axis("off")
        stem = render.name.replace("_render.png", "")
        name = save(fig, out, f"fit_pair_{stem}")
        psnr = next((v["psnr_db"] for v in views if v["name"].rsplit(".", 1)[0] == stem), None)
        figs.append(Figure("Fit", name, f"Held-out view {stem}",
                           "Rendered from the fitted Gaussians beside the photo" +
                           (f": PSNR {psnr:.2f} dB." if psnr is not None else ".")))
    return figs
