"""The export's dense cloud from a run's fit: time and the cloud against the synthetic town's surface, for
each variant of the export config given.

    python tools/bench_export.py runs/demo [--variant search=seen --variant search=all]
        [--rounds 1] [--json docs/bench/export_demo.json]
    python tools/bench_export.py runs/brighton --against ../shared/data/brighton_uav/model.laz [--variant ...]

Each ``--variant`` is a comma-separated list of ``ExportConfig`` overrides (``search=all,passes=2``); the
variants run one after the other, ``--rounds`` times in that order, so that the machine's drift falls on
all of them. Scores: the cloud against ``synth/gt/surface.ply``: accuracy, completeness, precision /
recall / F at 0.2 and 0.5 m. With ``--against`` (a reference cloud of a real site, such as OpenDroneMap's
of the same photos): the cloud against it after a rigid ICP (``bench_real_data.compare_clouds``): the median
distance and the share of the reference's points within 0.25 m of ours, and ours within 0.25 m of it.
"""

from __future__ import annotations

import pathlib
import tempfile
import time

from _variants import finish, variant_parser


def main(argv=None) -> int:
    parser = variant_parser(__doc__, "a run folder with fit/ and synth/gt/surface.ply (or --against)")
    parser.add_argument("--against", help="score against this cloud (a real site's reference) instead of synth/gt")
    args = parser.parse_args(argv)
    from gsrecon.core.config import from_dict, load_config, to_dict
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.core.runtime import configure_threads
    from gsrecon.eval.cloud import cloud_metrics
    from gsrecon.splat.config import ExportConfig
    from gsrecon.splat.export import export_dense

    configure_threads()
    run = pathlib.Path(args.run)
    gt = None if args.against else read_cloud(run / "synth" / "gt" / "surface.ply").xyz
    variants = args.variant or ["search=seen", "search=all"]
    rows = {v: {"config": to_dict(load_config(ExportConfig, overrides=v.split(","))), "seconds": []}
            for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for v, row in rows.items():
                cfg = from_dict(ExportConfig, row["config"])
                out = pathlib.Path(tmp) / "dense.ply"
                t = time.perf_counter()
                export_dense(run / "fit", out, cfg)
                row["seconds"].append(round(time.perf_counter() - t, 1))
                if args.against:
                    from bench_real_data import compare_clouds

                    res = compare_clouds(out, pathlib.Path(args.against), with_scale=False)
                    icp = res["icp"]
                    row.update({"points": res["ours_points"], "icp_median_m": round(icp["median_m"], 4),
                                **{k: round(icp[k], 4) for k in ("theirs_within_0.25_m", "ours_within_0.25_m")}})
                else:
                    m = cloud_metrics(read_cloud(out).xyz, gt, (0.2, 0.5))
                    row.update({"points": m.n_pred, "accuracy_mean_m": round(m.accuracy_mean_m, 4),
                                "completeness_mean_m": round(m.completeness_mean_m, 4),
                                **{f"{k}_{t}": round(getattr(m, k)[t], 4)
                                   for k in ("precision", "recall", "fscore") for t in (0.2, 0.5)}})
                print(v, row, flush=True)
    finish(rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
