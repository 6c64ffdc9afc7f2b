"""Start-up time of the command line: each command in a fresh interpreter, the median of ``--repeat`` runs,
and the libraries of the heavy set it loaded.

    python tools/bench_startup.py [--repeat 5] [--json docs/bench/startup.json]

Rows: ``gsrecon --version``, ``gsrecon --help``, ``gsrecon buildings --help``, and the imports of what
``gsrecon buildings`` and ``gsrecon fit`` run (their subcommand's parser and the stage's run module).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

HEAVY = ("torch", "lightning", "matplotlib", "onnxruntime", "ray", "open3d", "pycolmap", "trimesh", "sklearn")
CASES = {
    "gsrecon --version": "from gsrecon.cli import main\ntry:\n    main(['--version'])\nexcept SystemExit:\n    pass",
    "gsrecon --help": "from gsrecon.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass",
    "gsrecon buildings --help":
        "from gsrecon.cli import main\ntry:\n    main(['buildings', '--help'])\nexcept SystemExit:\n    pass",
    "imports of gsrecon buildings": "from gsrecon.cli import build_parser\nfrom gsrecon.pipeline.stages import STAGES\n"
                                    "build_parser(['buildings'])\nfrom gsrecon.core.lazy import resolve\n"
                                    "resolve(STAGES['buildings'].runner)",
    "imports of gsrecon fit": "from gsrecon.cli import build_parser\nfrom gsrecon.pipeline.stages import STAGES\n"
                              "build_parser(['fit'])\nfrom gsrecon.core.lazy import resolve\nresolve(STAGES['fit'].runner)",
}


def once(code: str) -> tuple[float, list[str]]:
    probe = (f"import time\nt0 = time.perf_counter()\n{code}\nimport sys, json\n"
             f"print(json.dumps([time.perf_counter() - t0, sorted({{m.split('.')[0] for m in sys.modules}})]))")
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    wall = time.perf_counter() - t
    _, mods = json.loads(out.splitlines()[-1])
    return wall, [m for m in HEAVY if m in mods]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args(argv)
    rows = {}
    for name, code in CASES.items():
        runs = [once(code) for _ in range(args.repeat)]
        rows[name] = {"median_s": round(statistics.median(r[0] for r in runs), 3),
                      "min_s": round(min(r[0] for r in runs), 3), "heavy_loaded": runs[0][1]}
        print(f"{name:32s} median {rows[name]['median_s']:6.2f} s  loads {', '.join(rows[name]['heavy_loaded']) or '-'}")
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
           "repeat": args.repeat, "rows": rows}
    if args.json:
        from gsrecon.core.io.atomic import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
