"""A stage of the package as data: :class:`Stage` (name, config type, inputs, outputs, where its ``run`` is,
summary) and :class:`StageReport`, what a ``run`` returns. The command line and ``gsrecon run`` call the same
``run``."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable

from gsrecon.core.config import from_dict
from gsrecon.core.lazy import resolve


@dataclasses.dataclass
class StageReport:
    """What a stage's ``run`` returns: the summary (numbers for the manifest and the run table), its timings,
    a table for the command line (``cols``, ``rows``), and the in-memory result a later stage of the same
    run may take instead of reading the files back (the ground stage's :class:`GroundResult`)."""

    summary: dict
    timings: dict = dataclasses.field(default_factory=dict)
    table: tuple[list[str], list[dict]] | None = None
    result: Any = None
    failed: str = ""          # a stage that ran but whose outcome is a failure (the check stage) says why


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage. ``inputs`` name what ``run`` reads (``?`` marks an optional one), ``outputs`` the files it
    writes in its folder. ``runner`` is where its run function is (``"module:function"``), imported when the
    stage runs, so that the table, its configs and the command line load none of the stages' libraries
    (:mod:`gsrecon.pipeline.runs`). ``run(inputs, out_dir, cfg, **options) -> StageReport``; ``options`` are
    run options of the command line that are not configuration (a block id, an executor). ``summary(report)`` is
    the one line the command line and the run table print. ``preset``: the config key that names a preset,
    and the function that makes the preset's config (``synth.preset``, ``fit.quality``)."""

    name: str
    what: str
    config: type | None
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    runner: str | None
    summary: Callable[[StageReport], str] = lambda report: ""
    preset: tuple[str, Callable[[str], Any]] | None = None
    issue: str = ""
    resumable: bool = False

    @property
    def built(self) -> bool:
        return self.runner is not None

    def run(self, inputs: dict, out: pathlib.Path, cfg, **options) -> StageReport:
        """The stage's run function (its module imported now) called on ``inputs``, writing into ``out``."""
        if self.runner is None:
            raise NotImplementedError(f"stage {self.name} is not built yet ({self.issue})")
        return resolve(self.runner)(inputs, out, cfg, **options)

    def make_config(self, data: dict | None, *, source: str | None, prefix: str = "", default_preset: str | None = None):
        """The stage's config from a mapping (its section of a YAML file plus overrides): the preset named by
        the preset key (else ``default_preset``; else the dataclass defaults), then the other keys."""
        if self.config is None:
            return None
        data = dict(data or {})
        base = None
        if self.preset is not None:
            key, make = self.preset
            name = data.pop(key, None) or default_preset
            base = make(name) if name else None
        return from_dict(self.config, data, source=source, prefix=prefix, base=base)


def path_or_none(value) -> pathlib.Path | None:
    return pathlib.Path(value) if value not in (None, "") else None
