import dataclasses
import json

import pytest

from gsrecon.core.workspace import MANIFEST, Workspace


@dataclasses.dataclass(frozen=True)
class Cfg:
    n: int = 1


def run_stage(ws, cfg, inputs, calls, fail=False):
    if ws.is_current("s", cfg, inputs):
        return "skipped"
    with ws.stage("s", cfg, inputs) as st:
        calls.append(cfg.n)
        (st.folder / "out.txt").write_text("x" * cfg.n)
        if fail:
            raise RuntimeError("killed mid-stage")
    return "ran"


def test_skip_when_manifest_matches_rerun_when_not(tmp_path):
    ws = Workspace(tmp_path / "run")
    src = tmp_path / "input.txt"
    src.write_text("a")
    calls = []
    assert run_stage(ws, Cfg(1), {"src": src}, calls) == "ran"
    assert run_stage(ws, Cfg(1), {"src": src}, calls) == "skipped"
    assert run_stage(ws, Cfg(2), {"src": src}, calls) == "ran"       # config changed
    src.write_text("b")
    assert run_stage(ws, Cfg(2), {"src": src}, calls) == "ran"       # input changed
    (ws.stage_dir("s") / "out.txt").write_text("tampered!")
    assert run_stage(ws, Cfg(2), {"src": src}, calls) == "ran"       # output changed size
    (ws.stage_dir("s") / "out.txt").unlink()
    assert run_stage(ws, Cfg(2), {"src": src}, calls) == "ran"       # output missing
    assert calls == [1, 2, 2, 2, 2]
    m = json.loads((ws.stage_dir("s") / MANIFEST).read_text())
    assert m["stage"] == "s" and m["config"] == {"n": 2} and "total" in m["timings_s"]
    assert m["outputs"] == {"out.txt": 2} and len(m["inputs"]["src"]) == 64


def test_killed_stage_is_not_trusted(tmp_path):
    ws = Workspace(tmp_path / "run")
    calls = []
    with pytest.raises(RuntimeError):
        run_stage(ws, Cfg(3), {}, calls, fail=True)
    assert not (ws.stage_dir("s") / MANIFEST).exists()
    assert run_stage(ws, Cfg(3), {}, calls) == "ran"
    assert calls == [3, 3]


def test_directory_inputs_are_hashed(tmp_path):
    ws = Workspace(tmp_path / "run")
    d = tmp_path / "imgs"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"1")
    calls = []
    run_stage(ws, Cfg(), {"images": d}, calls)
    assert run_stage(ws, Cfg(), {"images": d}, calls) == "skipped"
    (d / "b.jpg").write_bytes(b"2")
    assert run_stage(ws, Cfg(), {"images": d}, calls) == "ran"


def test_a_resumable_stage_goes_on_from_an_interrupted_attempt(tmp_path):
    """A fit killed after some blocks keeps their files (and checkpoints) for the next run with the same
    config and inputs; with another config, or for a stage that is not resumable, the folder is cleared."""
    ws = Workspace(tmp_path / "run")

    def attempt(cfg, resumable, fail):
        with ws.stage("s", cfg, {}, resumable=resumable) as st:
            seen = sorted(p.name for p in st.folder.iterdir() if not p.name.startswith("."))
            (st.folder / f"part{len(seen)}.txt").write_text("done")
            if fail:
                raise RuntimeError("killed")
        return seen

    with pytest.raises(RuntimeError):
        attempt(Cfg(1), True, True)
    assert attempt(Cfg(1), True, False) == ["part0.txt"]          # went on from the first part
    m = json.loads((ws.stage_dir("s") / MANIFEST).read_text())
    assert sorted(m["outputs"]) == ["part0.txt", "part1.txt"]     # the attempt record is not an output
    with pytest.raises(RuntimeError):
        attempt(Cfg(1), True, True)                               # after a finished run: cleared, as before
    assert attempt(Cfg(2), True, False) == []                     # another config: cleared
    with pytest.raises(RuntimeError):
        attempt(Cfg(3), False, True)
    assert attempt(Cfg(3), False, False) == []                    # not resumable: cleared
