"""The fit of a run's partition: wall time and held-out PSNR for each variant of the fit config given.

    python tools/bench_fit_run.py runs/demo --config configs/demo.yaml --variant workers=1 --variant workers=2
        [--rounds 1] [--json docs/bench/fit_workers_demo.json]

The fit settings are the run YAML's ``fit`` section (``--config``; without it the draft preset), each
``--variant`` a comma-separated list of ``FitConfig`` overrides applied on top (``workers=2,iterations=300``).
The variants run one after the other, ``--rounds`` times in that order, so that the machine's drift falls on
all of them; every fit starts from scratch in a temporary folder. Reported per variant: the wall time of
``gsrecon.splat.fit.fit`` (the per-block times add up to more when blocks run side by side), the blocks' own
times, and the merged blocks' held-out PSNR / SSIM.
"""

from __future__ import annotations

import dataclasses
import pathlib
import tempfile
import time

from _variants import finish, variant_parser


def main(argv=None) -> int:
    p = variant_parser(__doc__, "a run folder with partition/blocks.json")
    p.add_argument("--config", help="run YAML whose fit section is the base (e.g. configs/demo.yaml)")
    args = p.parse_args(argv)
    from gsrecon.core.config import from_dict, load_config, to_dict
    from gsrecon.core.runtime import configure_threads
    from gsrecon.splat.config import FitConfig, quality_config
    from gsrecon.splat.fit import fit

    configure_threads()
    run = pathlib.Path(args.run)
    if args.config:
        from gsrecon.pipeline import load_run_config

        base = load_run_config(args.config).fit
    else:
        base = quality_config("draft")
    base = dataclasses.replace(base, log_images_every=0)
    variants = args.variant or ["workers=1", "workers=2"]
    rows = {v: {"config": to_dict(load_config(FitConfig, overrides=v.split(","), base=base)), "seconds": [],
                "block_seconds": []} for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for k, (v, row) in enumerate(rows.items()):
                cfg = from_dict(FitConfig, row["config"])
                t = time.perf_counter()
                res = fit(run / "partition", pathlib.Path(tmp) / f"fit{r}_{k}", cfg, resume=False)
                row["seconds"].append(round(time.perf_counter() - t, 1))
                row["block_seconds"].append({b.block_id: b.seconds for b in res.blocks})
                row.update(test_psnr_db=round(res.scene_test.get("psnr_db") or float("nan"), 3),
                           test_ssim=round(res.scene_test.get("ssim") or float("nan"), 4),
                           gaussians=res.summary()["gaussians"])
                print(v, {key: row[key] for key in ("seconds", "test_psnr_db", "test_ssim", "gaussians")}, flush=True)
    finish(rows, args, config=args.config)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
