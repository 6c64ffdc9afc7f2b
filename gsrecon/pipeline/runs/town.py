"""The runs of the synthetic town (``synth``) and its check (``check``)."""

from __future__ import annotations

import pathlib

from gsrecon.core.io import write_json
from gsrecon.pipeline.runs.inputs import without
from gsrecon.pipeline.stage import StageReport
from gsrecon.synth import SynthConfig, synthesize
from gsrecon.synth.check import check_synth


def run_synth(inputs: dict, out: pathlib.Path, cfg: SynthConfig) -> StageReport:
    res = synthesize(cfg, out)
    return StageReport({"preset": cfg.preset, "seed": cfg.seed, **without(res.summary(), "out", "timings_s")},
                       dict(res.timings_s))


def run_check(inputs: dict, out: pathlib.Path, cfg=None) -> StageReport:
    result = check_synth(pathlib.Path(inputs["synth"]))
    write_json(out / "check.json", result)
    problems = result["missing"] + result["cityjson_problems"]
    return StageReport(result, failed=f"{problems[:3]}" if not result["ok"] else "")

