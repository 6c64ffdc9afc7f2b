"""The report's HTML: one page, its style inline, its pictures as files beside it, no request anywhere else
(links to the run's outputs are relative)."""

from __future__ import annotations

import html
import math

from gsrecon.core.run_folder import RunFolder
from gsrecon.report.plot import Figure

def key_figures(summary: dict, limit: int = 10) -> list[tuple[str, object]]:
    """The numbers (and short words) of a stage's summary and of its score against the truth, as
    ``(key, value)`` with dotted keys (``score.dice``): what the report's stage table shows."""
    out = []
    for prefix, d in (("", summary), ("score.", summary.get("score") or {})):
        for k, v in d.items():
            if isinstance(v, bool) or v is None:
                continue
            if isinstance(v, (int, float)) and math.isfinite(v):
                out.append((prefix + k, v))
            elif isinstance(v, str) and len(v) <= 32 and "/" not in v and k not in ("crs", "failed"):
                out.append((prefix + k, v))
    numbers = [kv for kv in out if not isinstance(kv[1], str)]
    words = [kv for kv in out if isinstance(kv[1], str)]
    scored = [kv for kv in numbers if kv[0].startswith("score.")]
    plain = [kv for kv in numbers if not kv[0].startswith("score.")]
    return (words[:2] + scored + plain)[:limit]


def format_value(v) -> str:
    """How the report writes a figure: integers whole, other numbers to 4 significant digits."""
    if isinstance(v, str):
        return v
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e15):
        return str(int(v))
    return f"{v:.4g}"


STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;
color:#222;padding:0 1em}
h1{margin-bottom:0}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}th,td{border:1px solid #ddd;padding:.25em .5em;
vertical-align:top;text-align:left}th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}
.fig{display:inline-block;margin:0 .4em 1em 0}figure{margin:0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.85em;color:#444;max-width:60em}.kv{white-space:nowrap;margin-right:.8em}
.kv b{font-weight:600}.bad{color:#b00}.note{color:#555;font-size:.9em}
"""


def esc(v) -> str:
    return html.escape(str(v), quote=True)


def stage_table(rf: RunFolder) -> str:
    rows = []
    for step in rf.steps:
        summary = rf.summary(step)
        figures = " ".join(f'<span class="kv" data-step="{esc(step)}" data-key="{esc(k)}">{esc(k)} '
                           f'<b>{esc(format_value(v))}</b></span>' for k, v in key_figures(summary))
        links = " ".join(f'<a href="../{esc(step)}/{esc(f)}">{esc(f)}</a>' for f in rf.outputs(step))
        status = rf.status(step)
        cls = ' class="bad"' if status.upper().startswith("FAILED") or summary.get("failed") else ""
        secs = rf.seconds(step)
        rows.append(f"<tr><td>{esc(step)}</td><td{cls}>{esc(status)}</td>"
                    f'<td class="num">{esc(format_value(round(secs, 1))) if secs is not None else ""}</td>'
                    f"<td>{figures}</td><td>{links}</td></tr>")
    others = [r for name, r in rf.rows.items() if name not in rf.manifests and name not in ("report", "viewer")]
    for r in others:
        rows.append(f'<tr><td>{esc(r["stage"])}</td><td class="bad">{esc(r.get("status", ""))}</td>'
                    f"<td></td><td></td><td></td></tr>")
    return ("<table><tr><th>stage</th><th>status</th><th>seconds</th><th>key figures</th><th>outputs</th></tr>"
            + "".join(rows) + "</table>")


BUILDING_COLUMNS = ("id", "status", "lod", "height_m", "rmse_m", "n_points", "footprint_area_m2", "valid")


def building_table(rf: RunFolder, step: str) -> str:
    report = rf.json(step, "report.json") or {}
    records = report.get("records") or []
    if not records:
        return ""
    truth = {b["pred"]: b for b in (rf.json(step, "metrics.json") or {}).get("buildings", []) if b.get("pred")}
    cols = list(BUILDING_COLUMNS) + (["iou", "f1"] if truth else [])
    head = "".join(f"<th>{esc(c)}</th>" for c in cols)
    body = []
    for r in records:
        r = {**r, **{k: truth.get(r.get("id"), {}).get(k) for k in ("iou", "f1")}}
        cells = []
        for c in cols:
            v = r.get(c)
            text = "" if v is None else ("yes" if v is True else "no" if v is False else format_value(v))
            bad = c == "status" and not r.get("model")
            cells.append(f'<td class="{"num" if isinstance(v, (int, float)) else ""}{" bad" if bad else ""}">'
                         f"{esc(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<h3>Buildings of the {esc(step)} step</h3><table><tr>{head}</tr>" + "".join(body) + "</table>")


def section_id(section: str) -> str:
    """The anchor of a section (``#buildings``)."""
    return "-".join(section.lower().split())


SECTIONS = ("Orthophoto and trees", "Surface", "Ground", "Buildings", "Evaluation", "Fit", "Wind")


def page(rf: RunFolder, figures: list[Figure], *, title: str, notes: list[str]) -> str:
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
             f"<style>{STYLE}</style></head><body>", f"<h1>{esc(title)}</h1>",
             f'<p class="note">Run folder {esc(rf.root.resolve())}. ' + " ".join(esc(n) for n in notes) + "</p>",
             '<h2 id="stages">Stages</h2>', stage_table(rf)]
    if (rf.root / "viewer" / "index.html").is_file():
        parts.insert(3, f'<p>The 3D viewer of this run: <a href="../viewer/index.html">viewer/index.html</a>, which '
                        f"a browser loads from a server, not from disk: <code>gsrecon serve "
                        f"{esc(rf.root / 'viewer')}</code>, then open the address it prints.</p>")
    for section in SECTIONS:
        figs = [f for f in figures if f.section == section]
        tables = [building_table(rf, s) for s in rf.steps] if section == "Buildings" else []
        tables = [t for t in tables if t]
        if not figs and not tables:
            continue
        parts.append(f'<h2 id="{section_id(section)}">{esc(section)}</h2>')
        for f in figs:
            parts.append(f'<div class="fig"><figure><img src="img/{esc(f.file)}" alt="{esc(f.title)}">'
                         f"<figcaption><b>{esc(f.title)}.</b> {esc(f.caption)}</figcaption></figure></div>")
        parts += tables
    parts.append("</body></html>")
    return "\n".join(parts)
