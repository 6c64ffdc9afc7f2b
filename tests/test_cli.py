"""The command line: subcommands, errors a user can cause, and `run` with manifests."""

import json
import re
import subprocess
import sys

import pytest

from gsrecon.cli import main
from helpers import run_with_town

SMALL = ["--set", "synth.lots_x=1", "--set", "synth.lots_y=1", "--set", "synth.oblique_count=0",
         "--set", "synth.supersample=1", "--set", "synth.tls_angular_step_deg=3"]


def test_stages_lists_built_and_unbuilt(capsys):
    assert main(["stages"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[2:]}
    assert rows["fit"].split()[1] == "yes" and rows["export"].split()[1] == "yes"
    assert rows["cfd"].split()[1] == "yes"


def test_run_twice_skips_and_reports(tmp_path, capsys):
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 2}\nstages: [synth, check, ground, buildings]\n")
    out = tmp_path / "runs" / "t"
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q", *SMALL]) == 0
    text = capsys.readouterr().out
    assert "results in" in text
    m = json.loads((out / "synth" / "manifest.json").read_text())
    assert m["stage"] == "synth" and m["config"]["seed"] == 2 and m["config"]["lots_x"] == 1
    assert m["summary"]["n_buildings"] == 1
    check = json.loads((out / "check" / "check.json").read_text())
    assert check["ok"] is True
    ground = json.loads((out / "ground" / "metrics.json").read_text())
    assert ground["total"] < 0.01 and (out / "ground" / "ground.las").exists() and (out / "ground" / "dtm.tif").exists()
    bm = json.loads((out / "buildings" / "metrics.json").read_text())
    assert len(bm["buildings"]) == 1 and bm["mean_footprint_iou"] > 0.8
    assert not (out / "buildings" / "ground").exists()           # the ground step's result, not a second one
    report = json.loads((out / "buildings" / "report.json").read_text())
    assert report["classes"]["used"] is False                    # the town's lidar classes are its truth
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q", *SMALL]) == 0
    assert "up to date (skipped)" in capsys.readouterr().out


def test_run_unknown_key_names_key_and_file(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("synth: {preset: tiny, lots_z: 3}\n")
    assert main(["run", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "synth.lots_z" in err and str(cfg) in err
    assert not (tmp_path / "r" / "synth").exists()


def test_run_unknown_stage(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("stages: [synth, sfn]\n")
    assert main(["run", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    assert "unknown stage 'sfn'" in capsys.readouterr().err


def test_synth_wrong_type_override(tmp_path, capsys):
    assert main(["synth", "--preset", "tiny", "--set", "ortho_gsd_m=fine", "--out", str(tmp_path / "x")]) == 2
    assert "'ortho_gsd_m'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_validate_command(tiny_town, tmp_path, capsys):
    assert main(["validate", str(tiny_town / "gt" / "buildings.city.json")]) == 0
    bad = tmp_path / "bad.city.json"
    doc = json.loads((tiny_town / "gt" / "buildings.city.json").read_text())
    first = next(iter(doc["CityObjects"].values()))
    first["geometry"][0]["boundaries"][0].pop()  # remove a face: the shell opens
    first["geometry"][0]["semantics"]["values"][0].pop()
    bad.write_text(json.dumps(doc))
    assert main(["validate", str(bad)]) == 1
    assert "watertight" in capsys.readouterr().out


def test_console_entry_point_and_module():
    r = subprocess.run([sys.executable, "-m", "gsrecon", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("gsrecon ")


def test_run_images_to_buildings_chain(tiny_town, tmp_path, capsys):
    """sfm -> partition -> fit -> export -> segment -> uav-ground -> uav-buildings wired in `run` (a
    20-iteration fit: the wiring and the artefacts, not the quality, which tools/bench_fit.py measures)."""
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 0}\n"
                   "stages: [synth, sfm, partition, fit, export, segment, uav-ground, uav-buildings]\n"
                   "sfm: {known_poses: true}\npartition: {blocks_x: 1, blocks_y: 1}\n"
                   "fit: {quality: draft, iterations: 20, downscale: 4, checkpoint_every: 10}\n"
                   "export: {downscale: 4, passes: 1}\n")
    out = run_with_town(tiny_town, tmp_path / "runs" / "chain")
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "failed" not in text, text
    assert "synth          up to date (skipped)" in text, text      # the copied town is the run's
    ex = json.loads((out / "export" / "metrics.json").read_text())
    assert ex["n_pred"] > 1000 and 0 < ex["fscore"]["0.5"] <= 1
    assert (out / "export" / "ortho.tif").exists() and (out / "export" / "dsm.tif").exists()
    fit = json.loads((out / "fit" / "manifest.json").read_text())
    assert fit["summary"]["fitted"] == 1
    seg = json.loads((out / "segment" / "metrics.json").read_text())
    assert seg["rendered"] and seg["ortho"] == str(out / "export" / "ortho.tif")   # images only, not the true ortho
    assert 0 < seg["scored_share"] <= 1
    gm = json.loads((out / "uav-ground" / "metrics.json").read_text())      # against the town's surfaces
    assert 0 < gm["labelled"] <= 1 and gm["points"] > 100 and -1 <= gm["kappa"] <= 1
    assert 0 <= gm["building_as_ground"] <= 1
    # the same score from the command line, off the written ground.las (millimetre coordinates)
    assert main(["evaluate", "ground", "--pred", str(out / "uav-ground"), "--gt", str(out / "synth"),
                 "--out", str(tmp_path / "g.json")]) == 0
    assert json.loads((tmp_path / "g.json").read_text())["kappa"] == pytest.approx(gm["kappa"], abs=0.01)
    capsys.readouterr()
    assert main(["evaluate", "ground", "--pred", str(out / "export" / "dense.ply"), "--gt", str(out / "synth")]) == 2
    assert "no ASPRS classes" in capsys.readouterr().err
    bm = json.loads((out / "uav-buildings" / "metrics.json").read_text())
    assert "buildings" in bm and (out / "uav-buildings" / "buildings.city.json").exists()


def test_run_segments_the_true_orthophoto_when_nothing_is_exported(tiny_town, tmp_path, capsys):
    """Without an export stage the tree mask comes from the town's true orthophoto, scored on its grid."""
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 0}\nstages: [synth, segment]\n")
    out = run_with_town(tiny_town, tmp_path / "runs" / "seg")
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 0
    assert "failed" not in capsys.readouterr().out
    seg = json.loads((out / "segment" / "metrics.json").read_text())
    assert not seg["rendered"] and seg["ortho"].endswith("synth/ortho/ortho.tif")
    assert seg["scored_share"] == 1.0 and seg["dice"] > 0.8


def test_run_config_and_stage_list_come_from_the_stage_table(capsys):
    """One table: `RunConfig`'s sections are the config sections of the steps, every step runs a stage of
    the table, `gsrecon stages` lists every step, and an unknown key is answered with the table's keys."""
    import dataclasses

    from gsrecon.core.errors import ConfigError
    from gsrecon.pipeline import STAGES, STEPS, RunConfig, load_run_config

    sections = {s.section for s in STEPS if s.section}
    assert {f.name for f in dataclasses.fields(RunConfig)} == sections | {"input", "segment_model", "stages", "targets"}
    for step in STEPS:
        stage = STAGES[step.stage]
        assert step.section is None or stage.config is getattr(RunConfig(), step.section).__class__
        assert stage.built == (stage.runner is not None) and (stage.built or stage.issue)
    assert main(["stages"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()[2:]]
    assert listed == [s.name for s in STEPS]
    try:
        load_run_config(None, {"nosuch": 1})
    except ConfigError as e:
        assert all(name in str(e) for name in sections)
    else:
        raise AssertionError("an unknown key must be refused")
    # the presets of the table: the run's defaults are the demo town and a draft fit
    assert RunConfig().synth.preset == "demo" and RunConfig().fit.quality == "draft"
    assert load_run_config(None, {"fit": {"quality": "high"}}).fit.iterations == STAGES["fit"].preset[1]("high").iterations


def test_run_names_the_missing_step(tiny_town, tmp_path, capsys):
    """buildings stand on the ground step's result: without that step in the run, the row says so."""
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 0}\nstages: [synth, buildings]\n")
    out = run_with_town(tiny_town, tmp_path / "runs" / "nog")
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 1
    text = capsys.readouterr().out
    assert "failed: no ground.las from the ground step (ground is not in this run's stages)" in text, text
    assert not (out / "buildings").exists()


def test_a_step_from_an_older_gsrecon_without_a_declared_output_runs_again(tiny_town, tmp_path, capsys):
    """A ground folder whose manifest matches but which lacks a file the stage table declares (dsm.tif, which
    an older gsrecon did not write) is not current: the step runs again and writes it."""
    cfg = tmp_path / "run.yaml"
    cfg.write_text("synth: {preset: tiny, seed: 0}\nstages: [synth, ground]\n")
    out = run_with_town(tiny_town, tmp_path / "runs" / "old")
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 0
    m = json.loads((out / "ground" / "manifest.json").read_text())
    (out / "ground" / "dsm.tif").unlink()
    del m["outputs"]["dsm.tif"]
    (out / "ground" / "manifest.json").write_text(json.dumps(m))
    capsys.readouterr()
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^ground\s+done", text, re.M) and (out / "ground" / "dsm.tif").is_file(), text
    assert main(["run", "--config", str(cfg), "--out", str(out), "-q"]) == 0
    assert re.search(r"^ground\s+up to date \(skipped\)", capsys.readouterr().out, re.M)
