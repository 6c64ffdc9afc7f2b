"""The run report: every figure the tiny town's stages support, images that decode, no request beyond the
page's folder, the stage table's numbers those of the manifests; a folder without a finished stage
refused; the figures against a truth written from the scores' own data."""

import html.parser
import json
import os
import re

import numpy as np
import pytest
from PIL import Image

from gsrecon.cli import main
from gsrecon.core.errors import InputDataError
from gsrecon.core.run_folder import RunFolder
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.report.write import write_report
from gsrecon.report.page import format_value
from gsrecon.viewer import browser
from helpers import RUN_FOAM


class _Page(html.parser.HTMLParser):
    """The page's images, links and the stage table's figures (``data-step``, ``data-key``, shown text)."""

    def __init__(self):
        super().__init__()
        self.images, self.links, self.figures, self._fig = [], [], [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        if tag == "a":
            self.links.append(a["href"])
        if tag == "span" and "data-key" in a:
            self._fig = [a["data-step"], a["data-key"], ""]
        if tag == "b" and self._fig is not None:
            self._fig[2] = None           # the value is the <b> inside the span

    def handle_data(self, data):
        if self._fig is not None and self._fig[2] is None:
            self._fig[2] = data

    def handle_endtag(self, tag):
        if tag == "span" and self._fig is not None:
            self.figures.append(tuple(self._fig))
            self._fig = None


def _parse(path):
    p = _Page()
    p.feed(path.read_text())
    return p


def test_report_of_the_tiny_run_has_every_figure_its_stages_support(tiny_run):
    report = tiny_run / "report"
    page = _parse(report / "index.html")
    names = {src.split("/")[-1] for src in page.images}
    expected = {"ortho_trees.png", "hillshade_ground_dsm.png", "hillshade_ground_dtm.png", "ground_ground.png",
                "ground_errors_ground.png",
                "footprints_buildings.png", "models_buildings.png", "buildings_eval_buildings.png",
                "segment_eval.png"} | ({"wind_wind_270.png", "comfort.png"} if RUN_FOAM else set())
    assert names == expected, names ^ expected
    for src in page.images:
        with Image.open(report / src) as im:
            im.load()
            assert im.width > 200 and im.height > 150
            assert np.asarray(im.convert("L")).std() > 5       # a picture, not a blank
    text = (report / "index.html").read_text()
    assert not re.search(r"(https?:)?//[a-z]", text, re.I), "the page must not name an external resource"
    for href in page.links:
        assert not href.startswith(("/", "http")), href
        assert (report / href).exists(), href
    mf = json.loads((tiny_run / "buildings" / "manifest.json").read_text())
    assert "Buildings of the buildings step" in text and text.count("<tr>") > mf["summary"]["models"]


def test_report_stage_table_numbers_are_the_manifests(tiny_run):
    page = _parse(tiny_run / "report" / "index.html")
    steps = {step for step, _, _ in page.figures}
    assert {"synth", "segment", "ground", "buildings"} <= steps
    checked = 0
    for step, key, shown in page.figures:
        summary = json.loads((tiny_run / step / "manifest.json").read_text())["summary"]
        value = summary["score"][key[6:]] if key.startswith("score.") else summary[key]
        assert shown == format_value(value), (step, key, shown, value)
        if isinstance(value, (int, float)):
            assert float(shown) == pytest.approx(value, rel=5e-4, abs=1e-12)
            checked += 1
    assert checked >= 12
    dice = [s for st, k, s in page.figures if (st, k) == ("segment", "score.dice")]
    seg = json.loads((tiny_run / "segment" / "metrics.json").read_text())
    assert dice and float(dice[0]) == pytest.approx(seg["dice"], rel=5e-4)


def test_report_refuses_a_folder_without_a_finished_stage(tmp_path, capsys):
    (tmp_path / "run" / "fit").mkdir(parents=True)            # an unfinished stage: no manifest
    assert main(["report", str(tmp_path / "run"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "no finished stage" in err and "Traceback" not in err
    assert main(["report", str(tmp_path / "nowhere"), "-q"]) == 2
    assert "not a run folder" in capsys.readouterr().err
    with pytest.raises(InputDataError):
        RunFolder(tmp_path / "run")


def _fake_step(run, step, summary, files):
    d = run / step
    d.mkdir(parents=True)
    for name, doc in files.items():
        (d / name).write_text(json.dumps(doc))
    (d / "manifest.json").write_text(json.dumps({"stage": step, "summary": summary, "outputs": {},
                                                 "timings_s": {"total": 1.0}}))


def test_cloud_figures_come_from_the_scores_histogram_and_curve(tmp_path):
    """A cloud scored against a truth gets its histograms and F-score curve; the curve at the scored
    thresholds is the score itself; a step scored before histograms existed gets no figure."""
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 10, (4000, 3))
    pred = ref + rng.normal(0, 0.1, ref.shape)
    m = cloud_metrics(pred, ref, (0.2, 0.5)).to_json()
    t = np.asarray(m["curve"]["threshold_m"])
    for thr in (0.2, 0.5):
        i = int(np.argmin(abs(t - thr)))
        assert m["curve"]["fscore"][i] == pytest.approx(m["fscore"][f"{thr:g}"], abs=1e-12)
    assert sum(m["histogram"]["accuracy"]) == m["n_pred"] and sum(m["histogram"]["completeness"]) == m["n_ref"]
    run = tmp_path / "run"
    _fake_step(run, "export", {"points": len(pred)}, {"metrics.json": m})
    old = {k: v for k, v in m.items() if k not in ("histogram", "curve")}
    _fake_step(run, "fusion", {"fused_points": len(pred)}, {"metrics.json": old})
    res = write_report(run, run / "report")
    assert [f.file for f in res.figures] == ["cloud_eval_export.png"]
    assert (run / "report" / "img" / "cloud_eval_export.png").is_file()


def test_the_report_opens_from_disk_without_a_network(tiny_run):
    """In Chromium from file://: every picture decodes, no request leaves the report's folder, no error."""
    why = browser.missing()
    if why:
        if os.environ.get("CI") or os.environ.get("GSRECON_REQUIRE_BROWSER"):
            pytest.fail(f"the browser test must run here: {why}")
        pytest.skip(why)
    page = (tiny_run / "report" / "index.html").resolve()
    doc = browser.load_document(page.as_uri(), scroll_to=("buildings",))
    assert len(doc.images) == 9 + 2 * RUN_FOAM and all(ok for _, ok in doc.images), doc.images
    assert all(u.startswith(page.parent.as_uri()) for u in doc.urls), doc.urls
    assert not [c for c in doc.console if c["level"] == "SEVERE"], doc.console
    assert doc.image.std() > 5 and doc.sections["buildings"].std() > 5
