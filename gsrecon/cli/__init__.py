"""The ``gsrecon`` command: one subcommand per stage (each calls the stage's ``run`` of
:data:`gsrecon.pipeline.STAGES`), ``run`` chains them.

Every subcommand prints its resolved config at the start and a timing table at the end;
errors a user can cause end with a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from gsrecon import __version__
from gsrecon.cli.commands import COMMANDS
from gsrecon.core.errors import GsreconError
from gsrecon.core.runtime import configure_threads, setup_logging


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of ``gsrecon``: the subcommand named in ``argv`` with all its options (its module of
    :data:`~gsrecon.cli.commands.COMMANDS` imported), every other one by its help line; ``argv=None``:
    every subcommand in full."""
    p = argparse.ArgumentParser(prog="gsrecon", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"gsrecon {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    if argv is None:
        modules = dict.fromkeys(module for module, _ in COMMANDS.values())
    else:
        given = next((a for a in argv if not a.startswith("-")), None)
        modules = [COMMANDS[given][0]] if given in COMMANDS else []
    for module in modules:
        importlib.import_module(f"gsrecon.cli.{module}").register(sub)
    for name, (_, help_line) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=help_line)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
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
