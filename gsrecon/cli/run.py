"""``gsrecon run`` (the pipeline in one run folder) and ``gsrecon stages`` (the stage table)."""

from __future__ import annotations

import pathlib
import time

from gsrecon.cli.common import command, print_config, table
from gsrecon.core.config import parse_overrides
from gsrecon.pipeline.run import STEPS, load_run_config, run


def cmd_run(args) -> int:
    cfg = load_run_config(args.config, parse_overrides(args.set))
    print_config("run", cfg)
    t0 = time.perf_counter()
    rows = run(cfg, args.out)
    print(table(rows, ["stage", "status", "seconds", "what"]))
    print(f"results in {pathlib.Path(args.out).resolve()}  ({time.perf_counter() - t0:.0f} s)")
    failed = [r for r in rows if str(r.get("status", "")).startswith(("FAILED", "failed"))]
    return 1 if failed else 0


def cmd_stages(args) -> int:
    rows = []
    for step in STEPS:
        e = step.entry
        rows.append({"stage": step.name, "built": "yes" if e.built else f"not yet ({e.issue})",
                     "runs": e.name, "config": step.section or "-",
                     "inputs": ",".join(e.inputs) or "-", "outputs": ",".join(e.outputs) or "-", "what": step.what})
    print(table(rows, ["stage", "built", "runs", "config", "inputs", "outputs", "what"]))
    return 0


def register(sub) -> None:
    r = command(sub, "run", cmd_run, "run the pipeline stages in one run folder")
    r.add_argument("--out", required=True, help="run folder, e.g. runs/demo")
    command(sub, "stages", cmd_stages, "list the stages: built or not, config section, inputs, outputs", config=False)
