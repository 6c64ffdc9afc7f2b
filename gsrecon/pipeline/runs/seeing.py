"""The runs that show a run: the web viewer (``viewer``) and the HTML report (``report``)."""

from __future__ import annotations

import pathlib

from gsrecon.pipeline.stage import StageReport
from gsrecon.report.config import ReportConfig
from gsrecon.report.write import write_report
from gsrecon.viewer import write_site
from gsrecon.viewer.config import ViewerConfig


SERVE_HINT = "gsrecon serve {site} --port 8000"


def run_viewer(inputs: dict, out: pathlib.Path, cfg: ViewerConfig) -> StageReport:
    """The viewer site of the run folder ``inputs['run']`` (``order``: its steps in run order) in ``out``."""
    res = write_site(inputs["run"], out, cfg, order=inputs.get("order", ()))
    return StageReport({**res.summary(), "serve": SERVE_HINT.format(site=out)})


def run_report(inputs: dict, out: pathlib.Path, cfg: ReportConfig) -> StageReport:
    """The HTML report of the run folder ``inputs['run']`` (``order``: its steps in run order) in ``out``."""
    res = write_report(inputs["run"], out, cfg, order=inputs.get("order", ()))
    return StageReport(res.summary())

