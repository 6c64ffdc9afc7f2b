"""The synthetic town's own check: every output present, the ground-truth CityJSON valid, its solids watertight."""

from __future__ import annotations

import pathlib

from gsrecon.core.io.cityjson import validate_cityjson


def check_synth(folder: pathlib.Path) -> dict:
    """Validate a synth folder: expected files present, GT CityJSON valid, solids watertight."""
    expected = ["cameras.json", "ortho/ortho.tif", "ortho/ortho.json", "ortho/trees.png", "ortho/dsm.tif",
                "lidar/als.las", "lidar/tls.ply", "gt/buildings.city.json", "gt/planes.json", "gt/terrain.ply",
                "gt/trees.json", "gt/surface.ply", "gt/surface_all.ply"]
    missing = [e for e in expected if not (folder / e).is_file()]
    if not list((folder / "images").glob("*.jpg")):
        missing.append("images/*.jpg")
    problems = validate_cityjson(folder / "gt/buildings.city.json") if not missing else []
    return {"missing": missing, "cityjson_problems": problems, "ok": not missing and not problems}
