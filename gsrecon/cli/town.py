"""``gsrecon synth`` (the synthetic town) and ``gsrecon validate`` (CityJSON files)."""

from __future__ import annotations

from gsrecon.cli.commands import help_of
from gsrecon.cli.common import add_common, add_config, command, run_stage, stage_config
from gsrecon.core.io.cityjson import validate_cityjson
from gsrecon.synth.config import PRESETS


def cmd_synth(args) -> int:
    cfg = stage_config(args, "synth", preset=args.preset, default_preset="demo",
                       values={"seed": args.seed} if args.seed is not None else None)
    run_stage("synth", {}, args.out, cfg)
    return 0


def cmd_validate(args) -> int:
    problems = validate_cityjson(args.file, check_geometry=not args.schema_only)
    if problems:
        for p in problems:
            print(f"{args.file}: {p}")
        return 1
    print(f"{args.file}: valid (schema{'' if args.schema_only else ', references, watertight solids'})")
    return 0


def register(sub) -> None:
    s = sub.add_parser("synth", help=help_of("synth"))
    s.add_argument("--preset", choices=sorted(PRESETS), default=None)
    s.add_argument("--seed", type=int, default=None)
    add_config(s)
    s.add_argument("--out", required=True, help="output folder")
    add_common(s)
    s.set_defaults(func=cmd_synth)

    v = command(sub, "validate", cmd_validate, config=False)
    v.add_argument("file")
    v.add_argument("--schema-only", action="store_true")
