"""How smooth a fit's depth is, block by block: what makes its depth export dense or sparse.

    python tools/check_fit_depth.py FIT_DIR [--blocks block_0_1,...] [--views 4] [--confirmed] [--json J]

For each block, rendered from its first ``--views`` training views (at the export's resolution): the median
angle between the rendered normal (the Gaussians' shortest axes, alpha-blended) and the normal of the rendered
depth map (its central differences, :func:`gsrecon.splat.losses.depth_normals`), and the median |n_z| of the
depth normals (near 1 over flat ground and roofs). A fit whose Gaussians render the photographs but no one
surface has a rough depth: a large angle, a small |n_z|. With ``--confirmed``, also the share of the block's
rendered pixels that the export's propagation confirms (:func:`gsrecon.splat.export.counted_depth_points`,
over all its training views and the export's defaults; slow: the export of that block).
"""

from __future__ import annotations

import argparse
import json
import pathlib


def block_depth(fit: dict, block: dict, n_views: int, confirmed: bool) -> dict:
    import torch

    from gsrecon.splat.artifacts import crop_box, load_block_gaussians
    from gsrecon.splat.config import ExportConfig
    from gsrecon.splat.export import block_views, counted_depth_points
    from gsrecon.splat.losses import depth_normals, expected_depth

    cfg = ExportConfig()
    g, origin = load_block_gaussians(fit, block, crop=False)
    views = block_views(fit, block, cfg.downscale)
    angles, up = [], []
    with torch.no_grad():
        for v in views[:n_views]:
            r = g.render(v)
            n_depth, valid = depth_normals(expected_depth(r.depth, r.alpha), v.K, v.viewmat, v.camera_model)
            m = (valid & (r.alpha > 0.5))[..., 0]
            n = torch.nn.functional.normalize(r.normal[m], dim=-1)
            angles.append(torch.rad2deg(torch.acos((n * n_depth[m]).sum(-1).clamp(-1, 1))))
            up.append(n_depth[m][:, 2].abs())
    row = {"block": block["block_id"], "views": min(n_views, len(views)),
           "normal_angle_median_deg": round(float(torch.cat(angles).median()), 1),
           "depth_normal_up_median": round(float(torch.cat(up).median()), 3)}
    if confirmed:
        box = crop_box(block, fit["blocks"])
        local = [box[0] - origin[0], box[1] - origin[1], box[2] - origin[0], box[3] - origin[1]]
        cloud, share = counted_depth_points(g, views, cfg, local)
        row.update(confirmed_share=None if share is None else round(share, 3), points_uncropped=len(cloud))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fit", type=pathlib.Path)
    ap.add_argument("--blocks", help="comma-separated block ids (default: all)")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--confirmed", action="store_true")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    from gsrecon.splat.artifacts import read_fit

    fit = read_fit(args.fit)
    wanted = set(args.blocks.split(",")) if args.blocks else None
    rows = []
    for b in fit["blocks"]:
        if wanted is None or b["block_id"] in wanted:
            rows.append(block_depth(fit, b, args.views, args.confirmed))
            print(", ".join(f"{k} {v}" for k, v in rows[-1].items()), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"fit": str(args.fit), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
