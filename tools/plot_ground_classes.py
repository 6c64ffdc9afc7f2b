"""A picture of a ground result for inspection: the cloud's own colours (where it has them) beside the classes
``gsrecon ground`` wrote, seen from above, and a west-east section through the middle.

    python tools/plot_ground_classes.py GROUND_DIR [--cloud CLOUD] [--out docs/img/ground_NAME.png]
        [--section-m 2]

``GROUND_DIR``: the output of ``gsrecon ground CLOUD --out GROUND_DIR`` (its ``ground.las``). ``--cloud``: the
input, for its colours (``ground.las`` keeps them when the input had them). Ground brown, low vegetation
green, low noise magenta, the rest grey; the section shows the points within ``--section-m`` of the cloud's middle row.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

MAX_POINTS = 400_000


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ground", type=pathlib.Path)
    p.add_argument("--cloud", type=pathlib.Path)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("ground_classes.png"))
    p.add_argument("--section-m", type=float, default=2.0)
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.report.maps import class_colours

    out = read_cloud(args.ground / "ground.las")
    cls = out.fields["classification"]
    src = read_cloud(args.cloud) if args.cloud else out
    rgb = src.fields.get("rgb")
    xyz = out.xyz - np.floor(out.xyz.min(axis=0))
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(len(xyz), MAX_POINTS, replace=False)) if len(xyz) > MAX_POINTS else np.arange(len(xyz))
    colour = class_colours(cls)
    panels = 3 if rgb is not None else 2
    fig = plt.figure(figsize=(6 * (panels - 1), 8.5), dpi=110)
    grid = fig.add_gridspec(2, panels - 1, height_ratios=[3, 1])
    if rgb is not None:
        ax = fig.add_subplot(grid[0, 0])
        c = np.asarray(rgb, dtype=np.float64)
        c = c / (65535.0 if c.max() > 255 else 255.0)
        ax.scatter(xyz[idx, 0], xyz[idx, 1], s=0.4, c=c[idx], marker=".", linewidths=0, rasterized=True)
        ax.set_aspect("equal")
        ax.set_title("the cloud's colours")
    ax = fig.add_subplot(grid[0, panels - 2])
    ax.scatter(xyz[idx, 0], xyz[idx, 1], s=0.4, c=colour[idx], marker=".", linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    share = float((cls == 2).mean())
    low_veg = float((cls == 3).mean())
    ax.set_title(f"classes: ground (brown) {100 * share:.1f} %, low vegetation (green) {100 * low_veg:.1f} %, "
                 f"other (grey)", fontsize=9)
    mid = np.median(xyz[:, 1])
    sec = np.flatnonzero(np.abs(xyz[:, 1] - mid) <= args.section_m / 2)
    ax.axhline(mid, color="k", lw=0.6)
    ax = fig.add_subplot(grid[1, :])
    ax.scatter(xyz[sec, 0], xyz[sec, 2], s=1.0, c=colour[sec], marker=".", linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, from the cloud's west edge)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"section: the {len(sec):,} points within {args.section_m / 2:g} m of the line above")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"{args.out}: {len(out):,} points, {100 * share:.1f} % ground, {100 * low_veg:.1f} % low vegetation")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
