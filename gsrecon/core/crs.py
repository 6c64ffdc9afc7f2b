"""Coordinate reference systems: one pyproj CRS travels with every artefact and is written into it.

Where a CRS comes from: the input's own (LAS WKT or GeoTIFF keys, GeoTIFF CRS, GCP file header), the
UTM zone of photos' GPS, or ``--crs``. Two frames are declared here as engineering CRSs, so that
they travel and are written like any other:

- :data:`SYNTH_TOWN`: the synthetic town's local metric frame;
- :data:`SFM_ARBITRARY`: an SfM model that nothing placed (no GPS, no control points). Its scale
  is arbitrary, so every stage that measures in metres refuses it (:func:`require_metric`).

``None`` means "no CRS known" (for example a user's PLY without a sidecar): metric work goes on, with
a warning where the CRS is first found missing.
"""

from __future__ import annotations

import logging
import math
import pathlib

from pyproj import CRS
from pyproj.exceptions import CRSError

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import write_text

log = logging.getLogger(__name__)


def engineering_crs(name: str) -> CRS:
    """A local Cartesian frame (x east, y north, z up, metres) named ``name``."""
    axes = ",".join(f'AXIS["{a}",{d},ORDER[{i}],LENGTHUNIT["metre",1]]'
                    for i, (a, d) in enumerate([("easting (X)", "east"), ("northing (Y)", "north"),
                                                ("height (Z)", "up")], start=1))
    return CRS.from_wkt(f'ENGCRS["{name}",EDATUM["{name}"],CS[Cartesian,3],{axes}]')


SYNTH_TOWN_NAME = "gsrecon synthetic town (local metric frame)"
SFM_ARBITRARY_NAME = "gsrecon SfM model (arbitrary scale, not georeferenced)"


SYNTH_TOWN = engineering_crs(SYNTH_TOWN_NAME)
SFM_ARBITRARY = engineering_crs(SFM_ARBITRARY_NAME)


def parse_crs(value, source: str = "crs"):
    """A pyproj CRS from ``"EPSG:2056"``, an EPSG integer, WKT, PROJ JSON or a CRS; ``None`` stays ``None``."""
    if value is None or value == "":
        return None
    if isinstance(value, CRS):
        return value
    try:
        return CRS.from_user_input(int(value) if isinstance(value, int) or str(value).isdigit() else value)
    except (CRSError, TypeError, ValueError) as e:
        raise InputDataError(f"{source}: not a coordinate reference system: {str(value)[:80]!r} ({e})") from None


def crs_text(crs) -> str | None:
    """How JSON artefacts name a CRS: ``"EPSG:32615"`` where it has an EPSG code, WKT2 otherwise."""
    if crs is None:
        return None
    code = crs.to_epsg(min_confidence=90)
    return f"EPSG:{code}" if code else crs.to_wkt()


def crs_label(crs) -> str:
    """A short human name for messages and summaries."""
    if crs is None:
        return "no CRS"
    code = crs.to_epsg(min_confidence=90)
    return f"EPSG:{code} ({crs.name})" if code else crs.name


def is_arbitrary(crs) -> bool:
    return crs is not None and crs.name == SFM_ARBITRARY_NAME


def horizontal(crs):
    """The horizontal part of ``crs`` (a compound CRS's first component; a 3D projected CRS made 2D)."""
    if crs is None:
        return None
    if crs.is_compound:
        crs = crs.sub_crs_list[0]
    return crs.to_2d() if len(crs.axis_info) == 3 and not crs.is_engineering else crs


def same_crs(a, b) -> bool:
    """Whether two CRSs place x, y identically (vertical datums aside); engineering frames by name."""
    if a is None or b is None:
        return a is b
    a, b = horizontal(a), horizontal(b)
    if a.is_engineering or b.is_engineering:
        return a.is_engineering and b.is_engineering and a.name == b.name
    return a.equals(b, ignore_axis_order=True)


def common_crs(named: dict, target=None):
    """The one CRS of several inputs (``{name: crs or None}``); inputs without a CRS are taken to share it.

    Two inputs in different CRSs are an error naming both, unless ``target`` (``--crs``) is given:
    then ``target`` is returned and the caller reprojects.
    """
    known = [(n, c) for n, c in named.items() if c is not None]
    if target is not None:
        return parse_crs(target, "--crs")
    for n, c in known[1:]:
        if not same_crs(known[0][1], c):
            raise InputDataError(f"{known[0][0]} is in {crs_label(known[0][1])} but {n} is in {crs_label(c)}; "
                                 f"reproject one of them, or pass --crs EPSG:XXXX to reproject both")
    return known[0][1] if known else None


def require_metric(crs, source: str, what: str) -> None:
    """Refuse metric work (``what``) on a model of arbitrary scale or in degrees."""
    if is_arbitrary(crs):
        raise InputDataError(f"{source}: the model is not georeferenced (its scale is arbitrary), so {what} "
                             f"in metres would be meaningless; give the photos GPS or control points (--gcps)")
    if crs is not None and crs.is_geographic:
        raise InputDataError(f"{source}: {crs_label(crs)} is geographic (degrees); {what} needs a projected "
                             f"CRS in metres: reproject it, or pass --crs EPSG:XXXX")


def transform_points(xyz, src, dst):
    """``xyz`` [N, 3] from ``src`` to ``dst`` (x, y by the projection; z as the transformation gives it)."""
    import numpy as np
    from pyproj import Transformer

    if src is None or dst is None or src.is_engineering or dst.is_engineering:
        raise InputDataError(f"cannot reproject from {crs_label(src)} to {crs_label(dst)}: a local frame or a "
                             f"missing CRS has no relation to another")
    t = Transformer.from_crs(src, dst, always_xy=True)
    xyz = np.asarray(xyz, dtype=np.float64)
    x, y, z = t.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return np.column_stack([x, y, z])


def adopt(crs, target, source: str, kind: str = "points"):
    """What to do with an input in ``crs`` when the work is in ``target`` (``--crs``): ``"keep"`` (the same,
    or no target), ``"assign"`` (the input names none) or ``"reproject"`` (logged)."""
    if target is None or same_crs(crs, target):
        return "keep"
    if crs is None:
        log.info("%s: no CRS of its own; taken to be %s (--crs)", source, crs_label(target))
        return "assign"
    log.warning("%s: reprojecting the %s from %s to %s (--crs)", source, kind, crs_label(crs), crs_label(target))
    return "reproject"


def utm_crs(lon_deg: float, lat_deg: float):
    """The WGS 84 UTM zone containing (lon, lat): where photos' GPS positions are projected."""
    if not (-180 <= lon_deg <= 180 and -80 <= lat_deg <= 84):
        raise InputDataError(f"({lon_deg:.5f}, {lat_deg:.5f}) is outside the UTM zones (latitude -80..84); "
                             f"pass --crs EPSG:XXXX")
    zone = min(60, int(math.floor((lon_deg + 180) / 6)) + 1)
    return CRS.from_epsg((32600 if lat_deg >= 0 else 32700) + zone)


def cityjson_reference(crs) -> str | None:
    """CityJSON ``metadata.referenceSystem``: the OGC URL of an EPSG CRS (engineering frames have none)."""
    code = crs.to_epsg(min_confidence=90) if crs is not None else None
    return f"https://www.opengis.net/def/crs/EPSG/0/{code}" if code else None


# ---- sidecars for formats without a CRS of their own (PLY, OBJ, STL) -------------------------------

def sidecar_path(path) -> pathlib.Path:
    """``dense.ply`` -> ``dense.prj`` (the ESRI convention, read by QGIS and CloudCompare)."""
    return pathlib.Path(path).with_suffix(".prj")


def write_sidecar(path, crs) -> None:
    """Write ``crs`` (WKT) beside ``path``; without a CRS, remove a stale sidecar."""
    side = sidecar_path(path)
    if crs is None:
        side.unlink(missing_ok=True)
        return
    write_text(side, crs.to_wkt(pretty=True) + "\n")


def read_sidecar(path):
    """The CRS of the sidecar beside ``path``, or ``None`` without one."""
    side = sidecar_path(path)
    return parse_crs(side.read_text().strip(), str(side)) if side.is_file() else None
