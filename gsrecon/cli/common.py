"""What every subcommand shares: the common options, its config from ``--config``/``--set``, the printed
config and tables, and running one stage of the table (:data:`gsrecon.pipeline.STAGES`)."""

from __future__ import annotations

import argparse
import logging
import pathlib
import time

import yaml

from gsrecon.cli.commands import help_of
from gsrecon.core.config import from_dict, merge, parse_overrides, read_yaml, to_dict
from gsrecon.pipeline.stage import StageReport
from gsrecon.pipeline.stages import STAGES

log = logging.getLogger("gsrecon")


def add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config (the stage's section, or plain keys)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="only warnings and errors, no progress bars")
    p.add_argument("--verbose", "-v", action="store_true", help="debug logging")


def command(sub, name: str, func, help: str | None = None, *, config: bool = True, **kw) -> argparse.ArgumentParser:
    """A subcommand with the shared options (``--config``/``--set`` when it has a config, ``-q``/``-v``); its
    help line is the command table's (:data:`gsrecon.cli.commands.COMMANDS`) unless ``help`` gives one."""
    p = sub.add_parser(name, help=help or help_of(name), **kw)
    if config:
        add_config(p)
    add_common(p)
    p.set_defaults(func=func)
    return p


def print_config(title: str, cfg) -> None:
    log.info("%s config:\n%s", title, yaml.safe_dump(to_dict(cfg), sort_keys=False).rstrip())


def table(rows: list[dict], cols: list[str]) -> str:
    cells = [[("" if r.get(c) is None else (f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r[c])))
              for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(out)


def config_data(args, section: str, values: dict | None = None) -> tuple[dict, str]:
    """A subcommand's config mapping: ``section`` of ``--config`` (the whole file when it has no such
    section), then ``values`` (from the subcommand's own flags), then ``--set`` overrides; and its source."""
    path = getattr(args, "config", None)
    data: dict = {}
    if path:
        raw = read_yaml(path)
        data = dict(raw.get(section) or {}) if isinstance(raw, dict) and section in raw else raw
    overrides = parse_overrides(getattr(args, "set", None))
    if isinstance(data, dict):
        data = merge(merge(data, values or {}), overrides)
    source = (f"{path} + command-line overrides" if path else "command-line overrides") if overrides else path
    return data, source or "command line"


def flag_values(args, *names: str) -> dict:
    """The config keys that command-line flags of these ``names`` set (the ones given)."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def stage_config(args, name: str, *, preset: str | None = None, default_preset: str | None = None,
                 values: dict | None = None):
    """The config of stage ``name`` of the table (:func:`config_data`), on the preset ``preset`` (``--preset``,
    ``--quality``), else the one the file names, else ``default_preset``."""
    data, source = config_data(args, name, values)
    entry = STAGES[name]
    if preset and entry.preset and isinstance(data, dict):
        data = {**data, entry.preset[0]: preset}
    return entry.make_config(data, source=source, default_preset=default_preset)


def command_config(cls, args, section: str):
    """The config dataclass ``cls`` of a subcommand outside the stage table (:func:`config_data`)."""
    data, source = config_data(args, section)
    return from_dict(cls, data, source=source)


def run_stage(name: str, inputs: dict, out, cfg, **options) -> StageReport:
    """Run stage ``name`` as a subcommand: print its resolved config, run it, print its timings (or its
    table) and its summary line with the time and where the results are."""
    if cfg is not None:
        print_config(name, cfg)
    out = pathlib.Path(out)
    t0 = time.perf_counter()
    report = STAGES[name].run(inputs, out, cfg, **options)
    dt = time.perf_counter() - t0
    if report.table is not None:
        cols, rows = report.table
        print(table(rows, cols))
    elif report.timings:
        print(table([{"step": k, "seconds": v} for k, v in report.timings.items()], ["step", "seconds"]))
    print(f"{STAGES[name].summary(report)}; {dt:.1f} s -> {out}")
    return report
