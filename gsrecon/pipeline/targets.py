"""A run's quality targets: bounds on the figures its steps record, checked at the end of ``gsrecon run``.

In a run config (``configs/demo.yaml``), each target names a step, a figure of that step's manifest summary
(a dotted path; keys may hold dots themselves, as in ``fscore_0.5``) and a bound::

    targets:
      sfm.n_registered: ">= 64"
      fit.test_psnr_db: ">= 28"
      export.score.accuracy_m: "<= 0.15"

A figure that the run did not produce (the step did not run, failed, or records no such figure) is a target
not met, with that reason.
"""

from __future__ import annotations

import dataclasses
import operator
import re

from gsrecon.core.errors import ConfigError

OPS = {">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt}
_BOUND = re.compile(r"^\s*(>=|<=|>|<)\s*([-+0-9.eE]+)\s*$")


@dataclasses.dataclass(frozen=True)
class Target:
    step: str
    figure: str      # dotted path into the step's summary
    op: str
    bound: float

    @property
    def name(self) -> str:
        return f"{self.step}.{self.figure} {self.op} {self.bound:g}"


def parse_targets(data, steps: list[str], source: str) -> tuple[Target, ...]:
    """Targets from the ``targets`` mapping of a run config (``"step.figure": "OP BOUND"``)."""
    if data is None:
        return ()
    if not isinstance(data, dict):
        raise ConfigError(f"'targets' in {source}: expected a mapping of 'step.figure' to a bound like '>= 28'")
    out = []
    for key, text in data.items():
        step, _, figure = str(key).partition(".")
        if step not in steps or not figure:
            raise ConfigError(f"target {key!r} in {source}: name a step ({', '.join(steps)}) and a figure of it, "
                              f"as in 'fit.test_psnr_db'")
        m = _BOUND.match(str(text))
        if m is None:
            raise ConfigError(f"target {key!r} in {source}: the bound {text!r} must look like '>= 28' or '<= 0.15'")
        try:
            bound = float(m.group(2))
        except ValueError:
            raise ConfigError(f"target {key!r} in {source}: {m.group(2)!r} is not a number") from None
        out.append(Target(step, figure, m.group(1), bound))
    return tuple(out)


def figure_of(summary: dict, path: str):
    """The value at ``path`` in ``summary``: the longest key that matches at each level, so that keys with
    dots (``fscore_0.5``) resolve; None where there is none."""
    if path in summary:
        return summary[path]
    for i in range(len(path) - 1, 0, -1):
        if path[i] == "." and isinstance(summary.get(path[:i]), dict):
            found = figure_of(summary[path[:i]], path[i + 1:])
            if found is not None:
                return found
    return None


def check_targets(targets: tuple[Target, ...], summaries: dict[str, dict | None]) -> list[dict]:
    """One row per target: its name, the measured figure and whether it is met. ``summaries``: each step's
    summary (None for a step that did not run or failed)."""
    rows = []
    for t in targets:
        summary = summaries.get(t.step)
        value = figure_of(summary, t.figure) if summary else None
        if summary is None:
            row = {"measured": None, "met": False, "note": f"step {t.step} did not run"}
        elif not isinstance(value, (int, float)) or isinstance(value, bool):
            row = {"measured": value, "met": False, "note": f"{t.step} records no figure {t.figure!r}"}
        else:
            row = {"measured": value, "met": bool(OPS[t.op](value, t.bound)), "note": ""}
        rows.append({"target": t.name, **row})
    return rows
