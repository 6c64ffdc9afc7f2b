"""The run report: ``RUN/report/index.html``, one page with the stage table (status, time, key figures,
outputs), the pictures each finished stage supports (matplotlib, written beside the page in ``img/``) and
the per-building tables. A picture is drawn only where its data is in the run folder.

The names below are imported when first used (:func:`gsrecon.core.lazy.package_face`)."""

from gsrecon.core.lazy import package_face

__all__ = ["ReportConfig", "ReportResult", "write_report"]
__getattr__, __dir__ = package_face(__name__, {"ReportConfig": "config", "ReportResult": "write",
                                               "write_report": "write"})
