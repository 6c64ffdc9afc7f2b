"""The viewer stage's configuration and where CesiumJS is found, free of the site writer's imports (the
stage table and ``gsrecon run`` read them)."""

from __future__ import annotations

import dataclasses
import os
import pathlib

from gsrecon.core.errors import InputDataError

CESIUM_VERSION = "1.145.0"
CESIUM_HINT = (f"install it with `npm install cesium@{CESIUM_VERSION}` in the gsrecon folder (`make install` "
               f"does), or point GSRECON_CESIUM (or --cesium) at a CesiumJS Build/Cesium folder")


@dataclasses.dataclass(frozen=True)
class ViewerConfig:
    max_points: int = 400_000       # points of the cloud layer (a deterministic subset beyond)
    overlay_px: int = 2048          # the longer side of an imagery overlay
    cesium: str = ""                # a CesiumJS Build/Cesium folder (default: GSRECON_CESIUM, node_modules)


def find_cesium(explicit: str = "") -> pathlib.Path:
    """The CesiumJS ``Build/Cesium`` folder: ``explicit``, else ``$GSRECON_CESIUM``, else ``node_modules``
    in the working folder or beside the gsrecon package."""
    here = pathlib.Path(__file__).resolve().parents[2]
    build = "node_modules/cesium/Build/Cesium"
    candidates = [c for c in (explicit, os.environ.get("GSRECON_CESIUM", "")) if c] or \
        [pathlib.Path.cwd() / build, here / build]
    for c in candidates:
        if (pathlib.Path(c) / "Cesium.js").is_file():
            return pathlib.Path(c)
    raise InputDataError(f"CesiumJS not found ({', '.join(map(str, candidates))} has no Cesium.js): "
                         f"{CESIUM_HINT}")


def cesium_missing(explicit: str = "") -> str | None:
    """Why no viewer can be made here (CesiumJS not found), or None."""
    try:
        find_cesium(explicit)
    except InputDataError as e:
        return str(e)
    return None

