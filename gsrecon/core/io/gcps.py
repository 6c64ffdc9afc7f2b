"""Ground control point files: OpenDroneMap's ``gcp_list.txt``.

A first line naming the coordinate system, then one line per observation of a target in one image::

    geo_x geo_y geo_z im_x im_y image_name [gcp_name] [anything else]

``im_x im_y`` are pixel coordinates from the image's top-left corner, in the convention of COLMAP and of
``docs/architecture.md`` (pixel (u, v) has its centre at (u + 0.5, v + 0.5)). Lines without a name
are grouped by their coordinates, as OpenDroneMap does. ``#`` starts a comment.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import numpy as np

from gsrecon.core.crs import SYNTH_TOWN, SYNTH_TOWN_NAME, parse_crs
from gsrecon.core.errors import InputDataError

GCP_FILE = "gcp_list.txt"


@dataclasses.dataclass
class ControlPoint:
    name: str
    xyz: np.ndarray                                   # surveyed position, the file's frame
    observations: list = dataclasses.field(default_factory=list)   # (image_name, u, v)


def read_gcp_list(path) -> tuple[str, dict[str, ControlPoint]]:
    """(coordinate-system line, control points by name) of an OpenDroneMap ``gcp_list.txt``."""
    path = pathlib.Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputDataError(f"{path}: cannot read the control-point file ({e})") from None
    body = [(i + 1, ln.split("#", 1)[0].strip()) for i, ln in enumerate(lines)]
    body = [(n, ln) for n, ln in body if ln]
    if not body:
        raise InputDataError(f"{path}: empty control-point file (expected a coordinate-system line, then "
                             "'geo_x geo_y geo_z im_x im_y image_name [gcp_name]' lines)")
    crs, rows = body[0][1], body[1:]
    if len(crs.split()) >= 6 and _numbers(crs.split()[:5]) is not None:
        raise InputDataError(f"{path}: line {body[0][0]}: the first line must name the coordinate system, "
                             "not an observation")
    low = crs.lower().replace(" ", "")
    if "epsg:4326" in low or "longlat" in low or "latlong" in low:
        raise InputDataError(f"{path}: line {body[0][0]}: {crs!r} is geographic (degrees); the similarity "
                             "needs a projected metric frame (e.g. UTM: 'WGS84 UTM 32N' or an EPSG code in metres)")
    points: dict[str, ControlPoint] = {}
    for n, ln in rows:
        f = ln.split()
        vals = _numbers(f[:5]) if len(f) >= 6 else None
        if vals is None or not np.isfinite(vals).all():
            raise InputDataError(f"{path}: line {n}: expected 'geo_x geo_y geo_z im_x im_y image_name "
                                 f"[gcp_name]', got {ln!r}")
        xyz, uv = np.array(vals[:3]), vals[3:5]
        name = f[6] if len(f) >= 7 else "gcp@" + ",".join(f"{v:.3f}" for v in xyz)
        cp = points.setdefault(name, ControlPoint(name, xyz))
        if np.abs(cp.xyz - xyz).max() > 1e-6:
            raise InputDataError(f"{path}: line {n}: control point {name!r} given two positions "
                                 f"({cp.xyz.tolist()} and {xyz.tolist()})")
        cp.observations.append((f[5], float(uv[0]), float(uv[1])))
    if not points:
        raise InputDataError(f"{path}: no observations after the coordinate-system line")
    return crs, points


def gcp_crs(header: str, source: str):
    """The CRS a GCP file's first line names: OpenDroneMap's ``WGS84 UTM 32N``, ``EPSG:XXXX``, a PROJ string,
    WKT, or the synthetic town's frame."""
    m = re.fullmatch(r"WGS\s*84\s+UTM\s+(\d{1,2})\s*([NS])", header.strip(), re.IGNORECASE)
    if m:
        return parse_crs(f"EPSG:{(32600 if m.group(2).upper() == 'N' else 32700) + int(m.group(1))}", source)
    if header.strip() == SYNTH_TOWN_NAME:
        return SYNTH_TOWN
    return parse_crs(header.strip(), f"{source}: line 1")


def _numbers(fields: list[str]) -> list[float] | None:
    try:
        return [float(v) for v in fields]
    except ValueError:
        return None


def gcp_list_text(crs: str, points: list[ControlPoint]) -> str:
    """The ``gcp_list.txt`` text of ``points`` (one line per observation)."""
    lines = [crs]
    for cp in points:
        for image, u, v in cp.observations:
            lines.append(f"{cp.xyz[0]:.4f} {cp.xyz[1]:.4f} {cp.xyz[2]:.4f} {u:.3f} {v:.3f} {image} {cp.name}")
    return "\n".join(lines) + "\n"
