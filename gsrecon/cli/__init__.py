"""The ``gsrecon`` command: one subcommand per stage (each calls the stage's ``run`` of
:data:`gsrecon.pipeline.STAGES`), ``run`` chains them.

Every subcommand prints its resolved config at the start and a timing table at the end;
errors a user can cause end with a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys

from gsrecon import __version__
from gsrecon.cli import cfd, clouds, evaluate, fusion, images, run, show, town
from gsrecon.core.errors import GsreconError
from gsrecon.core.runtime import configure_threads, setup_logging

GROUPS = (town, images, clouds, fusion, cfd, evaluate, run, show)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gsrecon", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"gsrecon {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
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
