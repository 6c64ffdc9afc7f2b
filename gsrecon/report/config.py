"""The report stage's configuration, free of matplotlib (the stage table reads it)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    title: str = "gsrecon run report"
