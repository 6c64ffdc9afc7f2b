"""Writing the run report (:func:`write_report`)."""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import shutil

from gsrecon.core.io.atomic import write_text
from gsrecon.report import charts, maps
from gsrecon.core.run_folder import RunFolder
from gsrecon.report.config import ReportConfig
from gsrecon.report.page import page
from gsrecon.report.plot import Figure

log = logging.getLogger(__name__)

# every picture of the report, in page order within each section
FIGURES = (maps.ortho_trees, maps.hillshades, maps.ground_classes, maps.footprints, charts.models,
           charts.cloud_eval, charts.buildings_eval, charts.segment_eval, charts.fit_views, maps.wind)


@dataclasses.dataclass
class ReportResult:
    page: pathlib.Path
    figures: list[Figure]
    steps: list[str]

    def summary(self) -> dict:
        return {"page": str(self.page), "figures": len(self.figures), "stages": len(self.steps)}


def write_report(run_dir, out, cfg: ReportConfig = ReportConfig(), *, order=(), notes=()) -> ReportResult:
    """The report of the run folder ``run_dir`` in ``out`` (``index.html`` and ``img/``); ``order``: the run's
    step names in run order; ``notes``: lines for the head of the page."""
    rf = RunFolder(pathlib.Path(run_dir), tuple(order))
    out = pathlib.Path(out)
    img = out / "img"
    shutil.rmtree(img, ignore_errors=True)
    figures: list[Figure] = []
    for make in FIGURES:
        figures += make(rf, img)
    path = out / "index.html"
    write_text(path, page(rf, figures, title=cfg.title, notes=list(notes)))
    log.info("report: %d figures of %d stages -> %s", len(figures), len(rf.steps), path)
    return ReportResult(path, figures, rf.steps)
