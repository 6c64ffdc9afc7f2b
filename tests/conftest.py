import os
import pathlib

import pytest

os.environ.setdefault("GSRECON_QUIET", "1")

from gsrecon.core.runtime import configure_threads  # noqa: E402

configure_threads()


@pytest.fixture(scope="session")
def town(tmp_path_factory):
    """``town(seed, preset="tiny", **overrides)``: the synthetic town of that config, made once per test run
    through the pipeline's synth step (so its folder carries the stage's manifest); returns its folder.
    Tests read it and never write into it; ``helpers.run_with_town`` copies it into a run folder."""
    from gsrecon.pipeline.run import RunConfig, run
    from gsrecon.synth import preset

    made: dict = {}

    def make(seed: int = 0, preset_name: str = "tiny", **overrides) -> pathlib.Path:
        key = (preset_name, seed, tuple(sorted(overrides.items())))
        if key not in made:
            root = tmp_path_factory.mktemp(f"town_{preset_name}_{seed}")
            rows = run(RunConfig(synth=preset(preset_name, seed=seed, **overrides), stages=("synth",)), root)
            assert rows[0]["status"] == "done", rows
            made[key] = root / "synth"
        return made[key]

    return make


@pytest.fixture(scope="session")
def tiny_town(town) -> pathlib.Path:
    """The ``tiny`` synthetic town (seed 0)."""
    return town(0)


@pytest.fixture(scope="session")
def tiny_scene():
    from gsrecon.synth import preset
    from gsrecon.synth.scene import build_scene

    return build_scene(preset("tiny", seed=0))


@pytest.fixture(scope="session")
def tiny_run(tiny_town, tmp_path_factory) -> pathlib.Path:
    """A finished run of the tiny town, made once: synth (the town copied in), segment (its true orthophoto),
    ground and buildings (its lidar), the coarse west-wind case where OpenFOAM is installed, viewer (where
    CesiumJS is) and report. Tests read it."""
    from gsrecon.pipeline.run import load_run_config, run
    from helpers import RUN_FOAM, run_with_town

    out = run_with_town(tiny_town, tmp_path_factory.mktemp("tiny_run") / "run")
    stages = ["synth", "segment", "ground", "buildings"] + (["cfd"] if RUN_FOAM else []) + ["viewer", "report"]
    cfg = load_run_config(None, {"synth": {"preset": "tiny", "seed": 0}, "stages": stages,
                                 "cfd": {"cell_m": 8, "iterations": 150}})
    rows = run(cfg, out)
    bad = [r for r in rows if r["status"] not in ("done", "up to date (skipped)")
           and not (r["stage"] == "viewer" and r["status"].startswith("skipped: CesiumJS not found"))]
    assert not bad, bad
    return out
