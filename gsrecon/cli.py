"""The ``gsrecon`` command: one subcommand per stage, ``run`` chains them.

Every subcommand prints its resolved config at the start and a timing table at the end;
errors a user can cause end with a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import sys
import time

from gsrecon import __version__
from gsrecon.core.errors import GsreconError
from gsrecon.synth.config import PRESETS

log = logging.getLogger("gsrecon")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="only warnings and errors, no progress bars")
    p.add_argument("--verbose", "-v", action="store_true", help="debug logging")


def _print_config(title: str, cfg) -> None:
    from gsrecon.core.config import to_dict

    import yaml

    log.info("%s config:\n%s", title, yaml.safe_dump(to_dict(cfg), sort_keys=False).rstrip())


def _table(rows: list[dict], cols: list[str]) -> str:
    cells = [[("" if r.get(c) is None else (f"{r[c]:.1f}" if isinstance(r.get(c), float) else str(r[c])))
              for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(out)


def cmd_synth(args) -> int:
    from gsrecon.core.config import from_dict, merge, parse_overrides, read_yaml
    from gsrecon.synth import SynthConfig, preset, synthesize

    data = read_yaml(args.config) if args.config else {}
    data = dict(data.get("synth", data)) if isinstance(data, dict) else data
    name = args.preset or data.pop("preset", None) or "demo"
    data.pop("preset", None)
    if args.seed is not None:
        data["seed"] = args.seed
    data = merge(data, parse_overrides(args.set))
    cfg = from_dict(SynthConfig, data, source=args.config or "command line", base=preset(name))
    _print_config("synth", cfg)
    out = pathlib.Path(args.out)
    res = synthesize(cfg, out)
    rows = [{"step": k, "seconds": v} for k, v in res.timings_s.items()]
    print(_table(rows, ["step", "seconds"]))
    print(f"synthetic town ({cfg.preset}, seed {cfg.seed}): {res.n_images} images, {res.n_buildings} buildings, "
          f"{res.n_trees} trees, {res.n_als_points} ALS points, {res.n_tls_points} TLS points -> {out}")
    return 0


def cmd_validate(args) -> int:
    from gsrecon.core.io.cityjson import validate_cityjson

    problems = validate_cityjson(args.file, check_geometry=not args.schema_only)
    if problems:
        for p in problems:
            print(f"{args.file}: {p}")
        return 1
    print(f"{args.file}: valid (schema{'' if args.schema_only else ', references, watertight solids'})")
    return 0


def cmd_run(args) -> int:
    from gsrecon.core.config import parse_overrides
    from gsrecon.pipeline import load_run_config, run

    cfg = load_run_config(args.config, parse_overrides(args.set))
    _print_config("run", cfg)
    t0 = time.perf_counter()
    rows = run(cfg, args.out)
    print(_table(rows, ["stage", "status", "seconds", "what"]))
    print(f"results in {pathlib.Path(args.out).resolve()}  ({time.perf_counter() - t0:.0f} s)")
    failed = [r for r in rows if str(r.get("status", "")).startswith(("FAILED", "failed"))]
    return 1 if failed else 0


def cmd_stages(args) -> int:
    from gsrecon.pipeline import STAGES

    print(_table([{"stage": s.name, "built": "yes" if s.built else f"not yet ({s.issue})", "what": s.what}
                  for s in STAGES], ["stage", "built", "what"]))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gsrecon", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"gsrecon {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic UAV town and its ground truth")
    s.add_argument("--preset", choices=sorted(PRESETS), default=None)
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--config", help="YAML file (a 'synth:' section or plain keys)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")
    s.add_argument("--out", required=True, help="output folder")
    _add_common(s)
    s.set_defaults(func=cmd_synth)

    r = sub.add_parser("run", help="run the pipeline stages in one run folder")
    r.add_argument("--config", help="YAML run config (configs/demo.yaml)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")
    r.add_argument("--out", required=True, help="run folder, e.g. runs/demo")
    _add_common(r)
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("validate", help="validate a CityJSON file (schema, references, watertight solids)")
    v.add_argument("file")
    v.add_argument("--schema-only", action="store_true")
    _add_common(v)
    v.set_defaults(func=cmd_validate)

    st = sub.add_parser("stages", help="list the stages and which are built")
    _add_common(st)
    st.set_defaults(func=cmd_stages)
    return p


def main(argv: list[str] | None = None) -> int:
    from gsrecon.core.runtime import configure_threads, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet, verbose=args.verbose)
    if args.quiet:
        os.environ["GSRECON_QUIET"] = "1"
    configure_threads()
    try:
        return args.func(args)
    except GsreconError as e:
        print(f"gsrecon: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gsrecon: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
