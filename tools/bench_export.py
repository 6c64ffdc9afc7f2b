"""The export's dense cloud from a run's fit: time and the cloud against the synthetic town's surface, for
each variant of the export config given.

    python tools/bench_export.py runs/demo [--variant search=seen --variant search=all]
        [--rounds 1] [--json docs/bench/export_demo.json]

Each ``--variant`` is a comma-separated list of ``ExportConfig`` overrides (``search=all,passes=2``); the
variants run one after the other, ``--rounds`` times in that order, so that the machine's drift falls on
all of them. Scores: the cloud against ``synth/gt/surface.ply``: accuracy, completeness, precision /
recall / F at 0.2 and 0.5 m.
"""

from __future__ import annotations

import pathlib
import tempfile
import time

from _variants import finish, variant_parser


def main(argv=None) -> int:
    args = variant_parser(__doc__, "a run folder with fit/ and synth/gt/surface.ply").parse_args(argv)
    from gsrecon.core.config import from_dict, load_config, to_dict
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.core.runtime import configure_threads
    from gsrecon.eval.cloud import cloud_metrics
    from gsrecon.splat.config import ExportConfig
    from gsrecon.splat.export import export_dense

    configure_threads()
    run = pathlib.Path(args.run)
    gt = read_cloud(run / "synth" / "gt" / "surface.ply").xyz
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
                m = cloud_metrics(read_cloud(out).xyz, gt, (0.2, 0.5))
                row.update({"points": m.n_pred, "accuracy_mean_m": round(m.accuracy_mean_m, 4),
                            "completeness_mean_m": round(m.completeness_mean_m, 4),
                            **{f"{k}_{t}": round(getattr(m, k)[t], 4) for k in ("precision", "recall", "fscore")
                               for t in (0.2, 0.5)}})
                print(v, row, flush=True)
    finish(rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
