"""What the variant benchmarks share (``bench_export.py``, ``bench_fit_run.py``): the command line (a run
folder, ``--variant KEY=VALUE[,KEY=VALUE]`` repeated, ``--rounds``, ``--json``) and the result: per variant
its times and their median, with the machine and thread count."""

from __future__ import annotations

import argparse
import os
import platform
import statistics


def variant_parser(doc: str, run_help: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help=run_help)
    p.add_argument("--variant", action="append", metavar="KEY=VALUE[,KEY=VALUE]")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--json")
    return p


def finish(rows: dict, args, **extra) -> dict:
    """Each row's ``seconds_median``; the result written to ``args.json`` when given."""
    from gsrecon.core.runtime import num_threads

    for row in rows.values():
        row["seconds_median"] = statistics.median(row["seconds"])
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "threads": num_threads(), "run": str(args.run), **extra, "rows": rows}
    if args.json:
        from gsrecon.core.io.atomic import write_json

        write_json(args.json, result)
    return result
