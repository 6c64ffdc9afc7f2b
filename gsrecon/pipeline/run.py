"""``gsrecon run``: the stages chained in one run folder.

:data:`STEPS` is the run order: each step runs one stage of :data:`~gsrecon.pipeline.stages.STAGES` in its
own folder, with its inputs taken from the folders of the steps before it (the ground result travels in
memory within a run), and scores the outcome against the synthetic town's truth where one exists. A step
whose manifest matches its config and inputs is skipped (:mod:`gsrecon.core.workspace`); a stage not built
yet is listed as such and never faked. :class:`RunConfig` has one section per stage that a step runs.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time
from typing import Callable

import numpy as np

from gsrecon.core.config import ConfigError, merge, read_yaml
from gsrecon.core.io import write_json
from gsrecon.core.io.clouds import read_las, read_ply
from gsrecon.core.io.rasters import read_geotiff, read_raster
from gsrecon.core.workspace import Workspace
from gsrecon.eval.buildings import evaluate_buildings
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.eval.ground import filter_errors
from gsrecon.eval.masks import mask_metrics_on_grid
from gsrecon.geom.ground import GroundResult
from gsrecon.pipeline.stage import Stage, StageReport
from gsrecon.pipeline.stages import STAGES

log = logging.getLogger(__name__)

DEFAULT_PRESETS = {"synth": "demo", "fit": "draft"}      # the run's defaults (the demo town, a draft fit)
DEFAULT_SEGMENT_MODEL = "models/treeseg-synth.onnx"


@dataclasses.dataclass(frozen=True)
class Step:
    """One row of a run: ``stage`` run in the folder ``name`` with the config section ``section``.
    ``inputs(ctx)`` gives the stage's inputs (paths, or in-memory results of this run), ``hashed(ctx)`` the
    files whose contents decide whether the step is current, and ``score(ctx, folder, report)`` the
    figures against the truth (None where there is no truth)."""

    name: str
    stage: str
    what: str
    section: str | None = None
    inputs: Callable[["RunContext"], dict] = lambda ctx: {}
    hashed: Callable[["RunContext"], dict] = lambda ctx: {}
    manifest_config: Callable[["RunContext"], object] | None = None
    score: Callable[["RunContext", pathlib.Path, StageReport], dict | None] | None = None

    @property
    def entry(self) -> Stage:
        return STAGES[self.stage]


@dataclasses.dataclass
class RunContext:
    cfg: "RunConfig"
    ws: Workspace
    results: dict = dataclasses.field(default_factory=dict)     # step -> in-memory result of this run

    def dir(self, step: str) -> pathlib.Path:
        return self.ws.stage_dir(step)

    @property
    def synth(self) -> pathlib.Path:
        return self.dir("synth")

    @property
    def truth(self) -> bool:
        """Whether this run has the synthetic town's truth to score against."""
        return "synth" in self.cfg.stages and (self.synth / "gt").is_dir()

    def ground(self, step: str):
        """The ground result of ``step``: in memory when it ran in this run, else its folder."""
        return self.results.get(step) or self.dir(step)


def _ground_files(ctx: RunContext, step: str) -> dict:
    return {"ground_las": ctx.dir(step) / "ground.las", "dtm": ctx.dir(step) / "dtm.tif"}


def _segment_ortho(ctx: RunContext) -> tuple[pathlib.Path, bool]:
    """The orthophoto the tree mask comes from: the one rendered from the fitted scene when this run
    exports one (the images-only chain), else the town's true orthophoto."""
    if "export" in ctx.cfg.stages:
        return ctx.dir("export") / "ortho.tif", True
    return ctx.synth / "ortho" / "ortho.tif", False


# ---------------------------------------------------------------- scoring against the synthetic truth

def _score_export(ctx: RunContext, folder: pathlib.Path, report: StageReport) -> dict:
    m = cloud_metrics(read_ply(folder / "dense.ply").xyz, read_ply(ctx.synth / "gt" / "surface.ply").xyz,
                      (0.2, 0.5))
    write_json(folder / "metrics.json", {"reference": "synth/gt/surface.ply", **m.to_json(),
                                         "ortho_coverage": report.summary["ortho_coverage"]})
    return {"accuracy_m": m.accuracy_mean_m, "completeness_m": m.completeness_mean_m, "fscore_0.5": m.fscore[0.5],
            "fscore_0.2": m.fscore[0.2]}


def _score_segment(ctx: RunContext, folder: pathlib.Path, report: StageReport) -> dict:
    ortho, rendered = _segment_ortho(ctx)
    pred_r = read_geotiff(folder / "trees.tif")
    pred, grid = pred_r.array, pred_r.grid
    gt_r = read_raster(ctx.synth / "ortho" / "trees.png", sidecar=ctx.synth / "ortho" / "ortho.json")
    gt, gt_grid = gt_r.array, gt_r.grid
    gt = gt[..., 0] if gt.ndim == 3 else gt
    # a rendered orthophoto is scored where the fitted scene covers it (its DSM is finite there)
    valid = np.isfinite(read_geotiff(ortho.parent / "dsm.tif").array) if rendered else None
    m = mask_metrics_on_grid(pred, grid, gt, gt_grid, valid)
    write_json(folder / "metrics.json", {"ortho": str(ortho), "rendered": rendered, "model": ctx.cfg.segment_model,
                                         **m})
    return {"dice": m["dice"], "accuracy": m["accuracy"], "rendered_ortho": rendered, "scored_share": m["scored_share"]}


def _score_ground(ctx: RunContext, folder: pathlib.Path, report: StageReport) -> dict:
    als = read_las(ctx.synth / "lidar" / "als.las")
    res = report.result if isinstance(report.result, GroundResult) else None
    ground = res.ground if res is not None else read_las(folder / "ground.las").fields["classification"] == 2
    e = filter_errors(ground, als.fields["classification"] == 2)
    write_json(folder / "metrics.json", e)
    return {"total_error": e["total"], "type1": e["type1"], "type2": e["type2"], "kappa": e["kappa"]}


def _score_buildings(ctx: RunContext, folder: pathlib.Path, report: StageReport) -> dict:
    m = evaluate_buildings(folder, ctx.synth)
    write_json(folder / "metrics.json", m)
    return {"gt_buildings": len(m["buildings"]), "footprint_iou": m["mean_footprint_iou"], "plane_f1": m["planes"]["f1"]}


def _score_text(s: dict) -> str:
    if "accuracy_m" in s:
        return (f"accuracy {s['accuracy_m']:.3f} m, completeness {s['completeness_m']:.3f} m, F(0.5 m) "
                f"{s['fscore_0.5']:.3f}, F(0.2 m) {s['fscore_0.2']:.3f}")
    if "dice" in s:
        src = "rendered from the fitted scene" if s.get("rendered_ortho") else "true orthophoto"
        return f"({src}) Dice {s['dice']:.3f}, accuracy {s['accuracy']:.4f} against the true mask"
    if "total_error" in s:
        return (f"total error {100 * s['total_error']:.2f} % (type I {100 * s['type1']:.2f} %, type II "
                f"{100 * s['type2']:.2f} %) against its classes")
    if "plane_f1" in s:
        return (f"{s['gt_buildings']} true buildings, footprint IoU {s['footprint_iou']:.3f}, "
                f"roof-plane F1 {s['plane_f1']:.2f}")
    return ""


def _synth_file(rel: str) -> Callable[[RunContext], pathlib.Path]:
    return lambda ctx: ctx.synth / rel


STEPS: list[Step] = [
    Step("synth", "synth", "synthetic UAV town + ground truth", "synth"),
    Step("check", "check", "ground-truth validity (CityJSON schema, watertight solids, outputs present)",
         inputs=lambda ctx: {"synth": ctx.synth},
         hashed=lambda ctx: {"buildings": ctx.synth / "gt" / "buildings.city.json"},
         manifest_config=lambda ctx: {"synth": str(ctx.synth)}),
    Step("sfm", "sfm", "pycolmap SfM, georeferencing", "sfm",
         inputs=lambda ctx: {"images": ctx.synth / "images", "cameras": ctx.synth / "cameras.json",
                             **({"gcps": ctx.synth / "gcp_list.txt"} if (ctx.synth / "gcp_list.txt").is_file()
                                else {})},
         hashed=lambda ctx: {k: v for k, v in {"images": ctx.synth / "images", "cameras": ctx.synth / "cameras.json",
                                               "gcps": ctx.synth / "gcp_list.txt"}.items()
                             if k != "gcps" or v.is_file()}),
    Step("partition", "partition", "block partition", "partition",
         inputs=lambda ctx: {"sfm": ctx.dir("sfm")}, hashed=lambda ctx: {"sfm": ctx.dir("sfm") / "sfm.json"}),
    Step("fit", "fit", "per-block Gaussian splatting (Lightning, densification, GaussianPro propagation)", "fit",
         inputs=lambda ctx: {"blocks": ctx.dir("partition") / "blocks.json"},
         hashed=lambda ctx: {"blocks": ctx.dir("partition") / "blocks.json"}),
    Step("export", "export", "dense cloud, true orthophoto and DSM from the fitted blocks", "export",
         inputs=lambda ctx: {"fit": ctx.dir("fit")}, hashed=lambda ctx: {"fit": ctx.dir("fit") / "fit.json"},
         manifest_config=lambda ctx: {"export": ctx.cfg.export, "ortho_gsd_m": ctx.cfg.synth.ortho_gsd_m},
         score=_score_export),
    Step("segment", "segment", "tree mask of the orthophoto (U-Net, ONNX Runtime)", "segment",
         inputs=lambda ctx: {"ortho": _segment_ortho(ctx)[0], "model": pathlib.Path(ctx.cfg.segment_model)},
         hashed=lambda ctx: {"ortho": _segment_ortho(ctx)[0], "model": pathlib.Path(ctx.cfg.segment_model)},
         manifest_config=lambda ctx: {"config": ctx.cfg.segment, "model": ctx.cfg.segment_model},
         score=_score_segment),
    Step("ground", "ground", "ground filter of the airborne lidar (CSF + levelling + DTM re-test)", "ground",
         inputs=lambda ctx: {"cloud": ctx.synth / "lidar" / "als.las"},
         hashed=lambda ctx: {"als": ctx.synth / "lidar" / "als.las"}, score=_score_ground),
    Step("buildings", "buildings", "building solids from the airborne lidar, its ground and the town's true tree "
                                   "mask", "buildings",
         inputs=lambda ctx: {"cloud": ctx.synth / "lidar" / "als.las", "ground": ctx.ground("ground"),
                             "tree_mask": ctx.synth / "ortho" / "trees.png",
                             "tree_mask_grid": ctx.synth / "ortho" / "ortho.json"},
         hashed=lambda ctx: {"als": ctx.synth / "lidar" / "als.las", "trees": ctx.synth / "ortho" / "trees.png",
                             **_ground_files(ctx, "ground")},
         score=_score_buildings),
    Step("uav-ground", "ground", "ground filter of the images-only dense cloud", "ground",
         inputs=lambda ctx: {"cloud": ctx.dir("export") / "dense.ply"},
         hashed=lambda ctx: {"dense": ctx.dir("export") / "dense.ply"}),
    Step("uav-buildings", "buildings", "building solids from the images-only dense cloud, its ground and the "
                                       "segmented tree mask", "buildings",
         inputs=lambda ctx: {"cloud": ctx.dir("export") / "dense.ply", "ground": ctx.ground("uav-ground"),
                             "tree_mask": ctx.dir("segment") / "trees.tif"},
         hashed=lambda ctx: {"dense": ctx.dir("export") / "dense.ply", "trees": ctx.dir("segment") / "trees.tif",
                             **_ground_files(ctx, "uav-ground")},
         score=_score_buildings),
    Step("fusion", "fusion", "TLS + UAV registration, fusion, mesh (gsrecon register/fuse/mesh)"),
    Step("cfd", "cfd", "CFD domain, OpenFOAM case, comfort"),
]
STEP_NAMES = [s.name for s in STEPS]
SECTIONS = list(dict.fromkeys(s.section for s in STEPS if s.section))


def _section_default(section: str):
    return STAGES[section].make_config({}, source=None, default_preset=DEFAULT_PRESETS.get(section))


# one field per config section of the steps, then the run's own keys
RunConfig = dataclasses.make_dataclass(
    "RunConfig",
    [(name, STAGES[name].config, dataclasses.field(default_factory=lambda name=name: _section_default(name)))
     for name in SECTIONS]
    + [("segment_model", str, dataclasses.field(default=DEFAULT_SEGMENT_MODEL)),
       ("stages", tuple, dataclasses.field(default=tuple(STEP_NAMES)))],
    frozen=True)
RunConfig.__module__ = __name__
RunConfig.__doc__ = ("The run's configuration: one section per stage config (" + ", ".join(SECTIONS) +
                     "), the tree model (segment_model) and the steps to run (stages).")
RUN_KEYS = SECTIONS + ["segment_model", "stages"]


def load_run_config(path: str | pathlib.Path | None, overrides: dict | None = None) -> RunConfig:
    """A :class:`RunConfig` from YAML: one mapping per section (``synth: {preset: NAME, ...}``,
    ``fit: {quality: NAME, ...}``), ``segment_model: PATH``, ``stages: [...]``."""
    data = read_yaml(path) if path else {}
    if overrides:
        data = merge(data, overrides)
    source = str(path) if path else "defaults"
    unknown = sorted(set(data) - set(RUN_KEYS))
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]!r} in {source}; valid keys: {', '.join(sorted(RUN_KEYS))}")
    sections = {name: STAGES[name].make_config(data.get(name), source=source, prefix=f"{name}.",
                                               default_preset=DEFAULT_PRESETS.get(name)) for name in SECTIONS}
    stages = tuple(data.get("stages", STEP_NAMES))
    for s in stages:
        if s not in STEP_NAMES:
            raise ConfigError(f"unknown stage {s!r} in {source}; choose from {', '.join(STEP_NAMES)}")
    model = data.get("segment_model", DEFAULT_SEGMENT_MODEL)
    if not isinstance(model, str):
        raise ConfigError(f"'segment_model' in {source}: expected a path string, got {model!r}")
    return RunConfig(**sections, segment_model=model, stages=stages)


def _missing(inputs: dict) -> list[pathlib.Path]:
    return [v for v in inputs.values() if isinstance(v, pathlib.Path) and not v.exists()]


def _missing_text(ctx: RunContext, path: pathlib.Path) -> str:
    """What a missing input means: the output of an earlier step (name it), or a file of the run's own."""
    for step in STEPS:
        if path == ctx.dir(step.name) or ctx.dir(step.name) in path.parents:
            ran = "is not in this run's stages" if step.name not in ctx.cfg.stages else "did not write it"
            return f"no {path.name} from the {step.name} step ({step.name} {ran})"
    return f"missing input {path}"


def run_step(ctx: RunContext, step: Step) -> dict:
    """Run (or skip) one step; returns its row of the run table."""
    entry = step.entry
    row = {"stage": step.name, "what": step.what, "seconds": None}
    if not entry.built:
        row["status"] = f"not built yet ({entry.issue})"
        return row
    inputs = step.inputs(ctx)
    hashed = step.hashed(ctx)
    missing = _missing(hashed) + _missing(inputs)
    if missing:
        row["status"] = f"failed: {_missing_text(ctx, missing[0])}"
        return row
    config = step.manifest_config(ctx) if step.manifest_config else getattr(ctx.cfg, step.section)
    t0 = time.perf_counter()
    if ctx.ws.is_current(step.name, config, hashed):
        row["status"] = "up to date (skipped)"
        summary = (ctx.ws.manifest(step.name) or {}).get("summary", {})
    else:
        with ctx.ws.stage(step.name, config, hashed) as st:
            report = entry.run(inputs, st.folder, getattr(ctx.cfg, step.section) if step.section else None)
            if step.score is not None and ctx.truth:
                report.summary["score"] = step.score(ctx, st.folder, report)
            if report.failed:
                report.summary["failed"] = report.failed
            st.timings.update(report.timings)
            st.summary.update(report.summary)
        if report.result is not None:
            ctx.results[step.name] = report.result
        summary = report.summary
        row["status"] = "done"
    if summary.get("failed"):
        row["status"] = f"FAILED: {summary['failed']}"
    row["seconds"] = round(time.perf_counter() - t0, 1)
    row["folder"] = str(ctx.dir(step.name))
    line = entry.summary(StageReport(summary)) if summary else ""
    score = _score_text(summary.get("score") or {})
    row["what"] = f"{step.what}: " + "; ".join(p for p in (line, score) if p) if (line or score) else step.what
    return row


def run(cfg: RunConfig, out: str | pathlib.Path) -> list[dict]:
    """Run the configured steps in ``out``; returns one row per step for the report."""
    ctx = RunContext(cfg, Workspace(out))
    return [run_step(ctx, step) for step in STEPS if step.name in cfg.stages]
