"""Run folders: ``runs/NAME/`` with one sub-folder per stage and a ``manifest.json`` in each.

A stage's manifest records the stage name, its resolved config, hashes of its inputs,
the gsrecon version, timings and the files it wrote. It is written last (atomically),
so a folder without a valid manifest is an unfinished stage: the next run clears it
and starts again. A stage whose manifest matches (same config, same input hashes, same
version, every listed output present with its recorded size) is skipped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import pathlib
import shutil
import time

from gsrecon import __version__
from gsrecon.core.config import to_dict
from gsrecon.core.io.atomic import write_json

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
ATTEMPT = ".attempt.json"        # a resumable stage's config and inputs while it runs


def hash_path(path: pathlib.Path) -> str:
    """sha256 of a file, or of a folder's relative names and file contents (sorted)."""
    path = pathlib.Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


@dataclasses.dataclass
class StageRun:
    """A stage being run in ``folder``; call :meth:`timing` around its steps."""

    name: str
    folder: pathlib.Path
    config: dict
    inputs: dict[str, str]
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    summary: dict = dataclasses.field(default_factory=dict)

    @contextlib.contextmanager
    def timing(self, step: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[step] = round(self.timings.get(step, 0.0) + time.perf_counter() - t0, 3)


class Workspace:
    """``runs/NAME/``: where a run's stages write."""

    def __init__(self, root: str | pathlib.Path):
        self.root = pathlib.Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def stage_dir(self, name: str) -> pathlib.Path:
        return self.root / name

    def manifest(self, name: str) -> dict | None:
        path = self.stage_dir(name) / MANIFEST
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def is_current(self, name: str, config, inputs: dict[str, pathlib.Path] | None = None) -> bool:
        m = self.manifest(name)
        if m is None:
            return False
        if m.get("stage") != name or m.get("gsrecon_version") != __version__:
            return False
        if m.get("config") != json.loads(json.dumps(to_dict(config))):
            return False
        if m.get("inputs") != {k: hash_path(p) for k, p in (inputs or {}).items()}:
            return False
        folder = self.stage_dir(name)
        for rel, size in m.get("outputs", {}).items():
            f = folder / rel
            if not f.is_file() or f.stat().st_size != size:
                return False
        return True

    @contextlib.contextmanager
    def stage(self, name: str, config, inputs: dict[str, pathlib.Path] | None = None, *, resumable: bool = False):
        """Run a stage: clears an unfinished folder, yields a :class:`StageRun`, writes the manifest.

        The manifest is only written when the body finishes without an exception. A ``resumable`` stage
        (one that checkpoints, like the fit) keeps the folder of an interrupted attempt with the same config
        and inputs (``ATTEMPT``), so that it goes on from its checkpoints; any other folder is cleared.
        """
        folder = self.stage_dir(name)
        run = StageRun(name, folder, to_dict(config), {k: hash_path(p) for k, p in (inputs or {}).items()})
        attempt = {"config": run.config, "inputs": run.inputs}
        same = resumable and (folder / ATTEMPT).is_file() and json.loads((folder / ATTEMPT).read_text()) == \
            json.loads(json.dumps(attempt))
        if folder.exists() and not same:
            shutil.rmtree(folder)
        if same:
            log.info("stage %s: going on from the interrupted attempt in %s", name, folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / ATTEMPT, attempt)
        started = time.time()
        t0 = time.perf_counter()
        yield run
        (folder / ATTEMPT).unlink(missing_ok=True)
        outputs = {str(p.relative_to(folder)): p.stat().st_size
                   for p in sorted(folder.rglob("*")) if p.is_file() and p.name != MANIFEST}
        write_json(folder / MANIFEST, {
            "stage": name,
            "gsrecon_version": __version__,
            "config": run.config,
            "inputs": run.inputs,
            "started_unix": started,
            "timings_s": {**run.timings, "total": round(time.perf_counter() - t0, 3)},
            "summary": run.summary,
            "outputs": outputs,
        })
        log.info("stage %s done in %.1f s -> %s", name, time.perf_counter() - t0, folder)
