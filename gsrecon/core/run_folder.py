"""A finished run folder as the report and the viewer read it: the steps that wrote a manifest (in run order),
the run's table (``run.json``), and the files of each step, found again where a manifest names them by the
path the run was started with."""

from __future__ import annotations

import dataclasses
import json
import pathlib

from gsrecon.core.errors import InputDataError

MANIFEST = "manifest.json"
RUN_TABLE = "run.json"
OWN_STEPS = ("report", "viewer")        # the steps that show a run; they are not shown themselves


def _read(path: pathlib.Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


@dataclasses.dataclass
class RunFolder:
    """``root``: a run folder; ``order``: the step names in run order (steps not in it follow by name)."""

    root: pathlib.Path
    order: tuple[str, ...] = ()

    def __post_init__(self):
        self.root = pathlib.Path(self.root)
        if not self.root.is_dir():
            raise InputDataError(f"{self.root}: not a run folder (no such folder)")
        self.manifests: dict[str, dict] = {}
        rank = {name: i for i, name in enumerate(self.order)}
        for d in sorted(self.root.iterdir(), key=lambda p: (rank.get(p.name, len(rank)), p.name)):
            m = _read(d / MANIFEST) if d.is_dir() and d.name not in OWN_STEPS else None
            if m is not None and isinstance(m.get("summary"), dict):
                self.manifests[d.name] = m
        if not self.manifests:
            raise InputDataError(f"{self.root}: no finished stage in this run folder (no STAGE/{MANIFEST}); "
                                 f"run `gsrecon run --out {self.root}` first")
        table = _read(self.root / RUN_TABLE) or {}
        self.rows = {r["stage"]: r for r in table.get("rows", []) if isinstance(r, dict) and "stage" in r}

    @property
    def steps(self) -> list[str]:
        return list(self.manifests)

    def summary(self, step: str) -> dict:
        return self.manifests.get(step, {}).get("summary", {})

    def file(self, step: str, rel: str) -> pathlib.Path | None:
        """``STEP/REL`` of a finished step, if it is there."""
        path = self.root / step / rel
        return path if step in self.manifests and path.is_file() else None

    def each(self, rel: str) -> list[tuple[str, pathlib.Path]]:
        """(step, path) of every finished step that has ``STEP/REL``, in run order."""
        return [(step, self.root / step / rel) for step in self.manifests if (self.root / step / rel).is_file()]

    def each_json(self, rel: str, key: str) -> list[tuple[str, dict]]:
        """(step, document) of every finished step whose JSON ``STEP/REL`` holds a non-empty ``key``."""
        docs = [(step, _read(path)) for step, path in self.each(rel)]
        return [(step, d) for step, d in docs if d and d.get(key)]

    def json(self, step: str, rel: str) -> dict | None:
        path = self.file(step, rel)
        return _read(path) if path is not None else None

    def locate(self, value) -> pathlib.Path | None:
        """A path a manifest recorded (relative to where the run was started, or absolute): itself where it
        exists, else the same tail found in this run folder (``runs/demo/export/ortho.tif`` read in a copy
        of the folder), else None."""
        if not value:
            return None
        path = pathlib.Path(str(value))
        if path.exists():
            return path
        parts = path.parts
        for k in range(min(len(parts), 4), 0, -1):
            candidate = self.root.joinpath(*parts[-k:])
            if candidate.exists():
                return candidate
        return None

    def seconds(self, step: str) -> float | None:
        row = self.rows.get(step, {})
        if isinstance(row.get("seconds"), (int, float)):
            return float(row["seconds"])
        total = self.manifests.get(step, {}).get("timings_s", {}).get("total")
        return float(total) if isinstance(total, (int, float)) else None

    def status(self, step: str) -> str:
        return str(self.rows.get(step, {}).get("status", "done"))

    def orthophoto(self) -> pathlib.Path | None:
        """The run's orthophoto: the one it segmented (the segment step's summary or metrics name it), else
        the one rendered from the fitted scene, else the synthetic town's."""
        for value in (self.summary("segment").get("ortho"), (self.json("segment", "metrics.json") or {}).get("ortho")):
            path = self.locate(value)
            if path is not None:
                return path
        return self.file("export", "ortho.tif") or self.file("synth", "ortho/ortho.tif")

    def outputs(self, step: str, limit: int = 12) -> list[str]:
        """The step's top-level output files (the manifest's list, sub-folders left out)."""
        files = [rel for rel in self.manifests.get(step, {}).get("outputs", {}) if "/" not in rel]
        return files[:limit]
