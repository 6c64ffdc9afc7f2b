"""What the command line loads: `gsrecon --version`, `--help` and a cloud stage import none of torch,
Lightning, matplotlib, ONNX Runtime or Ray; every subcommand of the command table is defined by the module
the table names; every stage's run resolves; the packages' lazy faces give the same objects as their
modules."""

import argparse
import json
import subprocess
import sys

import pytest

from gsrecon.cli import build_parser
from gsrecon.cli.commands import COMMANDS
from gsrecon.core.lazy import package_face, resolve
from gsrecon.pipeline.stages import STAGES

HEAVY = ("torch", "lightning", "matplotlib", "onnxruntime", "ray", "open3d", "pycolmap")


def _loaded_after(code: str) -> set[str]:
    """The top-level packages a fresh interpreter has imported after running ``code``."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    return set(json.loads(out.splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["buildings", "--help"], ["ground", "--help"],
                                  ["cfd", "--help"]])
def test_the_command_line_starts_without_the_heavy_libraries(argv):
    code = ("from gsrecon.cli import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass")
    loaded = _loaded_after(code)
    assert not loaded & set(HEAVY), f"gsrecon {' '.join(argv)} imported {sorted(loaded & set(HEAVY))}"


def test_the_stage_table_and_its_configs_load_without_torch():
    code = "from gsrecon.pipeline.stages import STAGES\ncfgs = [s.config() for s in STAGES.values() if s.config]"
    assert not _loaded_after(code) & set(HEAVY)


def test_every_subcommand_is_defined_by_the_module_the_table_names():
    for module in dict.fromkeys(m for m, _ in COMMANDS.values()):
        sub = argparse.ArgumentParser().add_subparsers()
        __import__(f"gsrecon.cli.{module}", fromlist=["register"]).register(sub)
        assert set(sub.choices) == {n for n, (m, _) in COMMANDS.items() if m == module}, module
    full = build_parser(None)
    (sub,) = [a for a in full._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == set(COMMANDS)
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert all(helps[n] == h for n, (_, h) in COMMANDS.items())
    # a subcommand given in full, the others by their help line; an unknown one is refused by argparse
    one = build_parser(["ground"])
    (sub,) = [a for a in one._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == set(COMMANDS)
    assert one.parse_args(["ground", "c.las", "--out", "o"]).func.__name__ == "cmd_ground"
    with pytest.raises(SystemExit):
        build_parser(["nosuch"]).parse_args(["nosuch"])


def test_every_built_stage_runs_a_function_that_resolves():
    for stage in STAGES.values():
        if stage.built:
            assert callable(resolve(stage.runner)), stage.name
    with pytest.raises(ValueError, match="module:attribute"):
        resolve("gsrecon.pipeline.runs.clouds")


def test_a_lazy_package_face_gives_the_modules_objects():
    import gsrecon.splat as splat
    from gsrecon.splat import rasterize
    from gsrecon.splat.rasterizer import rasterize as direct

    assert rasterize is direct and "rasterize" in dir(splat)
    with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
        splat.nosuch  # noqa: B018
    getattr_, dir_ = package_face("gsrecon.splat", {"bin_tiles": "rasterizer"})
    assert getattr_("bin_tiles") is splat.bin_tiles and "bin_tiles" in dir_()
