"""A run's quality targets (``targets:`` of a run config): parsed, checked against the steps' summaries,
written into run.json and printed at the end of ``gsrecon run``."""

import json

import pytest
from helpers import run_with_town

from gsrecon.core.errors import ConfigError
from gsrecon.pipeline.run import STEP_NAMES, load_run_config
from gsrecon.pipeline.targets import Target, check_targets, figure_of, parse_targets


def test_bad_targets_are_config_errors_that_name_the_target():
    with pytest.raises(ConfigError, match="mapping"):
        parse_targets([">= 1"], STEP_NAMES, "x.yaml")
    with pytest.raises(ConfigError, match="'nostep.n'.*name a step"):
        parse_targets({"nostep.n": ">= 1"}, STEP_NAMES, "x.yaml")
    with pytest.raises(ConfigError, match="'fit'.*name a step"):
        parse_targets({"fit": ">= 1"}, STEP_NAMES, "x.yaml")
    with pytest.raises(ConfigError, match="'fit.test_psnr_db'.*must look like"):
        parse_targets({"fit.test_psnr_db": "at least 28"}, STEP_NAMES, "x.yaml")
    with pytest.raises(ConfigError, match="unknown config key"):
        load_run_config(None, {"target": {"fit.test_psnr_db": ">= 28"}})
    assert load_run_config(None, {"targets": {"fit.test_psnr_db": ">= 28"}}).targets == (
        Target("fit", "test_psnr_db", ">=", 28.0),)


def test_figures_with_dots_in_their_keys_resolve():
    summary = {"score": {"fscore_0.5": 0.93, "fscore_0.2": 0.84}, "n": 3, "a.b": {"c": 1}}
    assert figure_of(summary, "score.fscore_0.5") == 0.93
    assert figure_of(summary, "a.b.c") == 1
    assert figure_of(summary, "n") == 3
    assert figure_of(summary, "score.fscore_0.9") is None and figure_of(summary, "n.x") is None


def test_check_says_met_not_met_and_why_a_figure_is_missing():
    targets = parse_targets({"fit.test_psnr_db": ">= 28", "export.score.accuracy_m": "<= 0.15",
                             "sfm.n_registered": ">= 64", "export.score.fscore_0.5": ">= 0.9"}, STEP_NAMES, "x")
    rows = check_targets(targets, {"fit": {"test_psnr_db": 30.9}, "export": {"score": {"accuracy_m": 0.16}}})
    by = {r["target"]: r for r in rows}
    assert by["fit.test_psnr_db >= 28"]["met"] and by["fit.test_psnr_db >= 28"]["measured"] == 30.9
    assert not by["export.score.accuracy_m <= 0.15"]["met"]
    assert not by["sfm.n_registered >= 64"]["met"] and "did not run" in by["sfm.n_registered >= 64"]["note"]
    assert not by["export.score.fscore_0.5 >= 0.9"]["met"] and "no figure" in by["export.score.fscore_0.5 >= 0.9"]["note"]


def test_gsrecon_run_prints_and_records_its_targets(tiny_town, tmp_path, capsys):
    from gsrecon.cli import main

    out = run_with_town(tiny_town, tmp_path / "run")
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 0}\nstages: [synth]\n"
                   "targets: {synth.n_images: '>= 1', synth.n_buildings: '>= 99', fit.test_psnr_db: '>= 28'}\n")
    assert main(["run", "--config", str(cfg), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "quality targets: 1/3 met; NOT MET: synth.n_buildings >= 99, fit.test_psnr_db >= 28" in printed
    targets = json.loads((out / "run.json").read_text())["targets"]
    assert [t["met"] for t in targets] == [True, False, False]
    assert targets[0]["measured"] >= 1 and targets[2]["note"] == "step fit did not run"
