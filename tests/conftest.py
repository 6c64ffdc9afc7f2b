import os
import pathlib

import pytest

os.environ.setdefault("GSRECON_QUIET", "1")

from gsrecon.core.runtime import configure_threads  # noqa: E402

configure_threads()


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory) -> pathlib.Path:
    """The ``tiny`` synthetic town (seed 0), generated once per test session."""
    from gsrecon.synth import preset, synthesize

    out = tmp_path_factory.mktemp("tiny_town")
    synthesize(preset("tiny", seed=0), out)
    return out


@pytest.fixture(scope="session")
def tiny_scene():
    from gsrecon.synth import preset
    from gsrecon.synth.scene import build_scene

    return build_scene(preset("tiny", seed=0))
