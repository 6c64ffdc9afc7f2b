"""``gsrecon run``: the stages chained in one run folder, on the synthetic town or on the user's own data.

:data:`STEPS` is the run order: each step runs one stage of :data:`~gsrecon.pipeline.stages.STAGES` in its
own folder, with its inputs taken from the folders of the steps before it (the ground result travels in
memory within a run), and scores the outcome against the synthetic town's truth where one exists. A step
whose manifest matches its config and inputs is skipped (:mod:`gsrecon.core.workspace`); a stage not built
yet is listed as such and never faked. :class:`RunConfig` has one section per stage that a step runs and
an ``input`` section (:class:`RunInputs`, or ``--images/--gcps/--lidar/--tls/--ortho``).

Without inputs the run synthesises a town and works on its files. With them, every step that applies
runs on the user's data: photos give sfm -> partition -> fit -> export -> segment and the dense cloud's
ground and buildings; a lidar file gives ground -> buildings; an orthophoto is what segment reads. A step
whose input is absent is listed as skipped, with the reason. The photos' GPS is projected into
``input.crs``, else the lidar's CRS, else the site's UTM zone, so that the chains meet in one frame.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import shutil
import time
from typing import Callable


from gsrecon.core.config import ConfigError, from_dict, merge, read_yaml
from gsrecon.core.crs import crs_text, parse_crs
from gsrecon.core.errors import GsreconError, InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.clouds import las_crs
from gsrecon.core.run_folder import RUN_TABLE
from gsrecon.core.workspace import Workspace
from gsrecon.pipeline import scores
from gsrecon.pipeline.targets import check_targets, parse_targets
from gsrecon.pipeline.stage import Stage, StageReport
from gsrecon.pipeline.stages import STAGES
from gsrecon.viewer.config import cesium_missing

log = logging.getLogger(__name__)

DEFAULT_PRESETS = {"synth": "demo", "fit": "draft"}      # the run's defaults (the demo town, a draft fit)
DEFAULT_SEGMENT_MODEL = "models/treeseg-synth.onnx"       # the synthetic town's (0.1 m)
REAL_SEGMENT_MODEL = "models/treeseg-real.onnx"           # a user's orthophotos (0.5 m, fine-tuned on real data)
SYNTH_STATION = pathlib.Path(__file__).resolve().parents[1] / "cfd" / "station_synthetic.csv"   # the demo's wind


@dataclasses.dataclass(frozen=True)
class RunInputs:
    """The user's data (paths); all empty: the synthetic town."""

    images: str = ""   # folder of photos (EXIF/XMP GPS georeferences them)
    gcps: str = ""     # ground control points (OpenDroneMap gcp_list.txt)
    lidar: str = ""    # airborne lidar, LAS/LAZ/PLY
    tls: str = ""      # terrestrial scan
    pairs: str = ""    # homonymous points of the scan and the UAV cloud (CSV: name,xs,ys,zs,xt,yt,zt)
    ortho: str = ""    # an orthophoto (GeoTIFF) for the tree mask
    crs: str = ""      # the CRS to work in ("EPSG:2056"); default: the lidar's, else the photos' UTM zone

    def given(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v and k != "crs"}


# where each kind of input lies in the synthetic town
SYNTH_FILES = {"images": "images", "cameras": "cameras.json", "gcps": "gcp_list.txt", "lidar": "lidar/als.las",
               "tls": "lidar/tls.ply", "ortho": "ortho/ortho.tif"}
INPUT_FLAGS = {"images": "--images", "gcps": "--gcps", "lidar": "--lidar", "tls": "--tls", "pairs": "--pairs",
               "ortho": "--ortho"}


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
    needs: tuple = ()        # kinds of input (RunInputs fields) without which the step does not apply
    skip: Callable[["RunContext"], str | None] | None = None   # another reason it does not apply
    config: Callable[["RunContext"], object] | None = None   # the stage config, where the run adjusts it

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
    def synthetic(self) -> bool:
        """Whether the run works on the synthetic town (no user inputs)."""
        return not self.cfg.input.given()

    @property
    def truth(self) -> bool:
        """Whether this run has the synthetic town's truth to score against."""
        return self.synthetic and "synth" in self.cfg.stages and (self.synth / "gt").is_dir()

    def source(self, kind: str) -> pathlib.Path | None:
        """The input of ``kind``: the user's file, or the synthetic town's (control points only where the town
        has them), or None."""
        user = getattr(self.cfg.input, kind, "")
        if user:
            return pathlib.Path(user)
        if not self.synthetic or kind not in SYNTH_FILES:
            return None
        path = self.synth / SYNTH_FILES[kind]
        return path if kind != "gcps" or path.is_file() else None

    def skip_reason(self, step: "Step") -> str | None:
        for kind in step.needs:
            if self.source(kind) is None:
                return f"no {kind} given ({INPUT_FLAGS.get(kind, kind)})"
        return step.skip(self) if step.skip else None

    def work_crs(self):
        """The CRS the photos' GPS is projected into: ``input.crs``, else the lidar's (a projected one), else
        None (the photos' UTM zone)."""
        if self.cfg.input.crs:
            return parse_crs(self.cfg.input.crs, "input.crs")
        lidar = self.source("lidar")
        if lidar is not None and not self.synthetic and lidar.suffix.lower() in (".las", ".laz") and lidar.is_file():
            import laspy

            with laspy.open(str(lidar)) as f:
                crs = las_crs(f.header, lidar)
            return crs if crs is not None and crs.is_projected else None
        return None

    def segment_ortho(self) -> tuple[pathlib.Path | None, bool]:
        """The orthophoto the tree mask comes from: the user's (``--ortho``), else the one rendered from the
        fitted scene when this run exports one, else the town's true orthophoto (None: there is none)."""
        if self.cfg.input.ortho:
            return pathlib.Path(self.cfg.input.ortho), False
        if "export" in self.cfg.stages and self.source("images") is not None:
            return self.dir("export") / "ortho.tif", True
        return self.source("ortho"), False

    def ground(self, step: str):
        """The ground result of ``step``: in memory when it ran in this run, else its folder."""
        return self.results.get(step) or self.dir(step)


def _ground_files(ctx: RunContext, step: str) -> dict:
    return {"ground_las": ctx.dir(step) / "ground.las", "dtm": ctx.dir(step) / "dtm.tif"}


def _segment_skip(ctx: RunContext) -> str | None:
    return None if ctx.segment_ortho()[0] is not None else "no orthophoto (--ortho, or --images to render one)"


def _lidar_tree_mask(ctx: RunContext) -> dict:
    """The tree mask the lidar's buildings use: the town's true mask, else this run's segmented one."""
    if ctx.synthetic:
        return {"tree_mask": ctx.synth / "ortho" / "trees.png", "tree_mask_grid": ctx.synth / "ortho" / "ortho.json"}
    if "segment" in ctx.cfg.stages and ctx.segment_ortho()[0] is not None:
        return {"tree_mask": ctx.dir("segment") / "trees.tif"}
    return {}


def _fusion_target(ctx: RunContext) -> pathlib.Path | None:
    """What the scan is registered onto: this run's dense cloud from the photos, else the lidar."""
    if "export" in ctx.cfg.stages and ctx.source("images") is not None:
        return ctx.dir("export") / "dense.ply"
    return ctx.source("lidar")


def _fusion_files(ctx: RunContext) -> dict:
    """The scan, the cloud it is registered onto, and the pairs file where one is given."""
    files = {"tls": ctx.source("tls"), "uav": _fusion_target(ctx)}
    return {**files, "pairs": pathlib.Path(ctx.cfg.input.pairs)} if ctx.cfg.input.pairs else files


def _sfm_inputs(ctx: RunContext) -> dict:
    files = {"images": ctx.source("images"), "cameras": ctx.source("cameras"), "gcps": ctx.source("gcps")}
    return {k: v for k, v in files.items() if v is not None}


def _sfm_config(ctx: RunContext):
    crs = ctx.work_crs()
    cfg = ctx.cfg.sfm
    return dataclasses.replace(cfg, crs=cfg.crs or (crs_text(crs) if crs is not None else ""))


def _ground_config(ctx: RunContext):
    """The ground config; on the synthetic town the lidar's classes (its truth) are not read."""
    cfg = ctx.cfg.ground
    return dataclasses.replace(cfg, classes="ignore") if ctx.synthetic and cfg.classes == "auto" else cfg


def _buildings_config(ctx: RunContext):
    """The buildings config; on the synthetic town, whose lidar classes are its truth, the classes are not
    read (``classes: auto`` becomes ``ignore``): the run scores what the methods find, not the truth."""
    cfg = ctx.cfg.buildings
    if ctx.synthetic and cfg.classes == "auto":
        return dataclasses.replace(cfg, classes="ignore")
    return cfg


def _cfd_source(ctx: RunContext) -> tuple[str, str] | None:
    """(buildings step, its ground step) whose solids the wind flows around: the lidar's, else the images'."""
    if "buildings" in ctx.cfg.stages and ctx.source("lidar") is not None:
        return "buildings", "ground"
    if "uav-buildings" in ctx.cfg.stages and ctx.source("images") is not None and "export" in ctx.cfg.stages:
        return "uav-buildings", "uav-ground"
    return None


def _cfd_skip(ctx: RunContext) -> str | None:
    """Why the wind case does not apply: no buildings step, or one that made no valid solid (a site without
    buildings: there is nothing for the wind to flow around)."""
    source = _cfd_source(ctx)
    if source is None:
        return "no buildings step in this run"
    summary = (ctx.ws.manifest(source[0]) or {}).get("summary", {})
    if summary.get("valid", summary.get("models")) == 0:
        return f"the {source[0]} step made no valid building solid ({summary.get('candidates', 0)} candidates)"
    return None


def _cfd_files(ctx: RunContext) -> dict:
    """The buildings and their DTM; the tree crowns: the synthetic town's true ones (as the lidar's buildings
    take its true tree mask), else the segmented mask's with the ground step's DSM; the synthetic station year for the comfort at the points, and the orthophoto its
    comfort map is drawn over."""
    b, g = _cfd_source(ctx)
    files = {"buildings": ctx.dir(b) / "buildings.city.json", "dtm": ctx.dir(g) / "dtm.tif"}
    if ctx.truth:
        files["trees"] = ctx.synth / "gt" / "trees.json"
    elif "segment" in ctx.cfg.stages and ctx.segment_ortho()[0] is not None:     # crowns from the tree mask
        files.update(tree_mask=ctx.dir("segment") / "trees.tif", dsm=ctx.dir(g) / "dsm.tif")
    if ctx.synthetic:
        files["wind"] = SYNTH_STATION
        ortho = ctx.segment_ortho()[0]
        if ortho is not None:
            files["ortho"] = ortho
    return files


def _run_table(ctx: RunContext) -> dict:
    path = ctx.ws.root / RUN_TABLE
    return {"run_table": path} if path.is_file() else {}


def _synth_file(rel: str) -> Callable[[RunContext], pathlib.Path]:
    return lambda ctx: ctx.synth / rel


STEPS: list[Step] = [
    Step("synth", "synth", "synthetic UAV town + ground truth", "synth"),
    Step("check", "check", "ground-truth validity (CityJSON schema, watertight solids, outputs present)",
         inputs=lambda ctx: {"synth": ctx.synth},
         hashed=lambda ctx: {"buildings": ctx.synth / "gt" / "buildings.city.json"},
         manifest_config=lambda ctx: {"synth": str(ctx.synth)}),
    Step("sfm", "sfm", "pycolmap SfM, georeferencing", "sfm", needs=("images",),
         inputs=_sfm_inputs, hashed=_sfm_inputs, config=_sfm_config,
         manifest_config=_sfm_config),
    Step("partition", "partition", "block partition", "partition", needs=("images",),
         inputs=lambda ctx: {"sfm": ctx.dir("sfm")}, hashed=lambda ctx: {"sfm": ctx.dir("sfm") / "sfm.json"}),
    Step("fit", "fit", "per-block Gaussian splatting (Lightning, densification, GaussianPro propagation)", "fit",
         needs=("images",), inputs=lambda ctx: {"blocks": ctx.dir("partition") / "blocks.json"},
         hashed=lambda ctx: {"blocks": ctx.dir("partition") / "blocks.json"}),
    Step("export", "export", "dense cloud, true orthophoto and DSM from the fitted blocks", "export",
         needs=("images",), inputs=lambda ctx: {"fit": ctx.dir("fit")},
         hashed=lambda ctx: {"fit": ctx.dir("fit") / "fit.json"},
         manifest_config=lambda ctx: {"export": ctx.cfg.export, "ortho_gsd_m": ctx.cfg.synth.ortho_gsd_m},
         score=scores.score_export),
    Step("segment", "segment", "tree mask of the orthophoto (U-Net, ONNX Runtime)", "segment",
         inputs=lambda ctx: {"ortho": ctx.segment_ortho()[0], "model": pathlib.Path(ctx.cfg.segment_model),
                             "crs": ctx.cfg.input.crs},
         hashed=lambda ctx: {"ortho": ctx.segment_ortho()[0], "model": pathlib.Path(ctx.cfg.segment_model)},
         manifest_config=lambda ctx: {"config": ctx.cfg.segment, "model": ctx.cfg.segment_model},
         score=scores.score_segment, skip=_segment_skip),
    Step("ground", "ground", "ground filter of the airborne lidar (CSF + levelling + DTM re-test)", "ground",
         needs=("lidar",), inputs=lambda ctx: {"cloud": ctx.source("lidar"), "crs": ctx.cfg.input.crs},
         hashed=lambda ctx: {"als": ctx.source("lidar")}, score=scores.score_ground, config=_ground_config,
         manifest_config=_ground_config),
    Step("buildings", "buildings", "building solids from the airborne lidar, its ground and the tree mask",
         "buildings", needs=("lidar",),
         inputs=lambda ctx: {"cloud": ctx.source("lidar"), "ground": ctx.ground("ground"), **_lidar_tree_mask(ctx),
                             "crs": ctx.cfg.input.crs},
         hashed=lambda ctx: {"als": ctx.source("lidar"), **_ground_files(ctx, "ground"),
                             **{k: v for k, v in _lidar_tree_mask(ctx).items() if k == "tree_mask"}},
         score=scores.score_buildings, config=_buildings_config, manifest_config=_buildings_config),
    Step("uav-ground", "ground", "ground filter of the images-only dense cloud", "ground", needs=("images",),
         inputs=lambda ctx: {"cloud": ctx.dir("export") / "dense.ply", "crs": ctx.cfg.input.crs},
         hashed=lambda ctx: {"dense": ctx.dir("export") / "dense.ply"}, score=scores.score_uav_ground),
    Step("uav-buildings", "buildings", "building solids from the images-only dense cloud, its ground and the "
                                       "segmented tree mask", "buildings", needs=("images",),
         inputs=lambda ctx: {"cloud": ctx.dir("export") / "dense.ply", "ground": ctx.ground("uav-ground"),
                             "tree_mask": ctx.dir("segment") / "trees.tif", "crs": ctx.cfg.input.crs},
         hashed=lambda ctx: {"dense": ctx.dir("export") / "dense.ply", "trees": ctx.dir("segment") / "trees.tif",
                             **_ground_files(ctx, "uav-ground")},
         score=scores.score_buildings),
    Step("fusion", "fusion", "the terrestrial scan registered onto the UAV cloud (or the lidar), fused, meshed",
         "fusion", needs=("tls",), skip=lambda ctx: None if _fusion_target(ctx) else "no UAV cloud or lidar to "
                                                                                     "register the scan onto",
         inputs=lambda ctx: {**_fusion_files(ctx), "crs": ctx.cfg.input.crs}, hashed=_fusion_files,
         score=scores.score_fusion),
    Step("cfd", "cfd", "urban wind around the buildings (an OpenFOAM case per wind direction, solved)", "cfd",
         skip=_cfd_skip,
         inputs=lambda ctx: _cfd_files(ctx), hashed=lambda ctx: _cfd_files(ctx)),
    # the run seen: made again whenever the run's table changed (every run; they take seconds)
    Step("viewer", "viewer", "web viewer of the run (CesiumJS, offline)", "viewer",
         inputs=lambda ctx: {"run": ctx.ws.root, "order": STEP_NAMES}, hashed=_run_table,
         skip=lambda ctx: cesium_missing(ctx.cfg.viewer.cesium)),
    Step("report", "report", "HTML run report", "report",
         inputs=lambda ctx: {"run": ctx.ws.root, "order": STEP_NAMES}, hashed=_run_table),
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
    + [("input", RunInputs, dataclasses.field(default_factory=RunInputs)),
       ("segment_model", str, dataclasses.field(default=DEFAULT_SEGMENT_MODEL)),
       ("stages", tuple, dataclasses.field(default=tuple(STEP_NAMES))),
       ("targets", tuple, dataclasses.field(default=()))],
    frozen=True)
RunConfig.__module__ = __name__
RunConfig.__doc__ = ("The run's configuration: one section per stage config (" + ", ".join(SECTIONS) +
                     "), the user's data (input), the tree model (segment_model), the steps to run (stages) and "
                     "the quality targets checked at the end (targets, :mod:`gsrecon.pipeline.targets`).")
RUN_KEYS = SECTIONS + ["input", "segment_model", "stages", "targets"]
USER_DATA_STEPS = [n for n in STEP_NAMES if n not in ("synth", "check")]
UP_TO_DATE = "up to date (skipped)"
FINISHED = ("done", UP_TO_DATE)        # the statuses of a step whose folder holds its outputs


def load_run_config(path: str | pathlib.Path | None, overrides: dict | None = None) -> RunConfig:
    """A :class:`RunConfig` from YAML: one mapping per section (``synth: {preset: NAME, ...}``,
    ``fit: {quality: NAME, ...}``), ``input: {images: DIR, lidar: FILE, ...}``, ``segment_model: PATH``,
    ``stages: [...]`` (default: every step; with inputs, every step but synth and check). The tree model defaults
to the synthetic town's, and with the user's inputs to the one fine-tuned on real orthophotos."""
    data = read_yaml(path) if path else {}
    if overrides:
        data = merge(data, overrides)
    source = str(path) if path else "defaults"
    unknown = sorted(set(data) - set(RUN_KEYS))
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]!r} in {source}; valid keys: {', '.join(sorted(RUN_KEYS))}")
    sections = {name: STAGES[name].make_config(data.get(name), source=source, prefix=f"{name}.",
                                               default_preset=DEFAULT_PRESETS.get(name)) for name in SECTIONS}
    inputs = from_dict(RunInputs, data.get("input") or {}, source=source, prefix="input.")
    stages = tuple(data.get("stages", USER_DATA_STEPS if inputs.given() else STEP_NAMES))
    for s in stages:
        if s not in STEP_NAMES:
            raise ConfigError(f"unknown stage {s!r} in {source}; choose from {', '.join(STEP_NAMES)}")
    if inputs.given() and {"synth", "check"} & set(stages):
        raise ConfigError(f"{source}: the stages synth and check make the synthetic town; they do not run on "
                          f"the user's data ({', '.join(INPUT_FLAGS[k] for k in inputs.given())})")
    check_inputs(inputs)
    model = data.get("segment_model", REAL_SEGMENT_MODEL if inputs.given() else DEFAULT_SEGMENT_MODEL)
    if not isinstance(model, str):
        raise ConfigError(f"'segment_model' in {source}: expected a path string, got {model!r}")
    targets = parse_targets(data.get("targets"), STEP_NAMES, source)
    return RunConfig(**sections, input=inputs, segment_model=model, stages=stages, targets=targets)


def check_inputs(inputs: RunInputs) -> None:
    """Every input named exists and is of the right kind; a clear error naming the flag otherwise."""
    for kind, value in inputs.given().items():
        path = pathlib.Path(value)
        if kind == "images":
            if not path.is_dir():
                raise InputDataError(f"--images {path}: not a folder of photos")
        elif not path.is_file():
            raise InputDataError(f"{INPUT_FLAGS[kind]} {path}: file not found")
    if inputs.crs:
        parse_crs(inputs.crs, "--crs")


def _missing(inputs: dict) -> list[pathlib.Path]:
    return [v for v in inputs.values() if isinstance(v, pathlib.Path) and not v.exists()]


def _missing_text(ctx: RunContext, path: pathlib.Path) -> str:
    """What a missing input means: the output of an earlier step (name it), or a file of the run's own."""
    for step in STEPS:
        if path == ctx.dir(step.name) or ctx.dir(step.name) in path.parents:
            ran = "is not in this run's stages" if step.name not in ctx.cfg.stages else "did not write it"
            return f"no {path.name} from the {step.name} step ({step.name} {ran})"
    return f"missing input {path}"


def _outputs_missing(ctx: RunContext, step: Step) -> list[str]:
    """The files the stage table says the step writes (plain names; ``BLOCK/``, ``mesh.EXT`` stand for
    several) that its folder lacks: a folder written by an older gsrecon that wrote fewer is not current."""
    return [o for o in step.entry.outputs if "/" not in o and o == o.lower()
            and not (ctx.dir(step.name) / o).is_file()]


def run_step(ctx: RunContext, step: Step) -> dict:
    """Run (or skip) one step; returns its row of the run table."""
    entry = step.entry
    row = {"stage": step.name, "what": step.what, "seconds": None}
    reason = ctx.skip_reason(step)
    if reason:
        row["status"] = f"skipped: {reason}"
        return row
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
    if ctx.ws.is_current(step.name, config, hashed) and not _outputs_missing(ctx, step):
        row["status"] = UP_TO_DATE
        summary = (ctx.ws.manifest(step.name) or {}).get("summary", {})
    else:
        try:
            with ctx.ws.stage(step.name, config, hashed, resumable=entry.resumable) as st:
                cfg = step.config(ctx) if step.config else getattr(ctx.cfg, step.section) if step.section else None
                report = entry.run(inputs, st.folder, cfg)
                if step.score is not None and ctx.truth:
                    report.summary["score"] = step.score(ctx, st.folder, report)
                if report.failed:
                    report.summary["failed"] = report.failed
                st.timings.update(report.timings)
                st.summary.update(report.summary)
        except GsreconError as e:        # the stage refused its input: say why, keep no half-written folder
            log.error("%s: %s", step.name, e)
            shutil.rmtree(ctx.dir(step.name), ignore_errors=True)
            row.update(status=f"FAILED: {e}", seconds=round(time.perf_counter() - t0, 1))
            return row
        if report.result is not None:
            ctx.results[step.name] = report.result
        summary = report.summary
        row["status"] = "done"
    if summary.get("failed"):
        row["status"] = f"FAILED: {summary['failed']}"
    row["seconds"] = round(time.perf_counter() - t0, 1)
    row["folder"] = str(ctx.dir(step.name))
    line = entry.summary(StageReport(summary)) if summary else ""
    score = scores.score_text(summary.get("score") or {})
    row["what"] = f"{step.what}: " + "; ".join(p for p in (line, score) if p) if (line or score) else step.what
    return row


def run(cfg: RunConfig, out: str | pathlib.Path) -> list[dict]:
    """Run the configured steps in ``out``; returns one row per step. ``out/run.json`` holds the rows of the
    steps done so far, rewritten after each one (the viewer and report steps read it), and at the end the
    quality targets of ``cfg.targets`` checked against the steps' summaries (``targets``)."""
    ctx = RunContext(cfg, Workspace(out))
    rows: list[dict] = []
    for step in STEPS:
        if step.name in cfg.stages:
            rows.append(run_step(ctx, step))
            write_json(ctx.ws.root / RUN_TABLE, {"steps": STEP_NAMES, "rows": rows})
    if cfg.targets:
        summaries = {r["stage"]: (ctx.ws.manifest(r["stage"]) or {}).get("summary")
                     for r in rows if r.get("status") in FINISHED}
        write_json(ctx.ws.root / RUN_TABLE, {"steps": STEP_NAMES, "rows": rows,
                                             "targets": check_targets(cfg.targets, summaries)})
    return rows
