"""Building footprints from the files users have (GeoJSON, GeoPackage, Shapefile, anything GDAL's OGR
reads), through pyogrio.

:func:`read_footprints` returns :class:`Footprints`: one polygon per feature with its id (the value of
``id_field``), the file's CRS, and per footprint what was repaired. A polygon that is not valid
(self-intersecting, a bow tie) is repaired with ``shapely.make_valid`` (its polygonal part; the largest
piece where it falls apart) and the repair is reported; a feature without polygonal geometry is left out
with the reason. A GeoJSON file without a ``crs`` member is read by GDAL as WGS 84 (RFC 7946); where its
coordinates are not degrees, the CRS is taken as unknown instead (``crs`` None).
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from gsrecon.core.crs import crs_label, parse_crs
from gsrecon.core.errors import InputDataError


@dataclasses.dataclass
class Footprints:
    ids: list[str]
    polygons: list                      # shapely Polygons, in the file's coordinates
    crs: object                         # pyproj CRS, or None where the file names none
    path: str
    repaired: dict = dataclasses.field(default_factory=dict)   # id -> what was repaired
    left_out: dict = dataclasses.field(default_factory=dict)   # id -> why the feature has no footprint

    def __len__(self) -> int:
        return len(self.ids)


def _polygon_parts(geom) -> list:
    """The non-empty Polygons of ``geom`` (multi-polygons and collections split)."""
    parts = [g for g in getattr(geom, "geoms", [geom]) if g.geom_type in ("Polygon", "MultiPolygon")]
    return [p for g in parts for p in getattr(g, "geoms", [g]) if not p.is_empty and p.area > 0]


def _polygonal(geom):
    """The polygonal part of ``geom`` as one Polygon (the largest piece), or None."""
    polys = _polygon_parts(geom)
    if not polys:
        return None
    return max(polys, key=lambda p: p.area)


def _read_layer(path, what: str):
    """``(fields, values, wkb, crs)`` of the first layer of ``path``; the CRS is None where the file names
    none, or where GeoJSON's default WGS 84 lies over coordinates that are not degrees."""
    import pyogrio

    path = pathlib.Path(path)
    if not path.exists():
        raise InputDataError(f"{path}: {what} file not found")
    try:
        info = pyogrio.read_info(str(path))
        meta, _, wkb, values = pyogrio.raw.read(str(path))
    except Exception as e:          # pyogrio raises DataSourceError, DataLayerError, ... and GDAL's own
        raise InputDataError(f"{path}: not a readable vector file ({e})") from None
    crs = parse_crs(meta["crs"], str(path)) if meta.get("crs") else None
    bounds = info.get("total_bounds")
    if crs is not None and crs.is_geographic and bounds is not None and np.all(np.isfinite(bounds)) and (
            max(abs(bounds[0]), abs(bounds[2])) > 180 or max(abs(bounds[1]), abs(bounds[3])) > 90):
        crs = None                  # GeoJSON's default WGS 84 over coordinates that are not degrees
    return [str(f) for f in meta["fields"]], values, wkb, crs


def read_polygons(path) -> tuple[list, object]:
    """Every polygon of ``path`` (multi-polygons split, invalid ones repaired with ``shapely.make_valid``),
    and the file's CRS (None where it names none): crown or canopy outlines, say."""
    import shapely

    _, _, wkb, crs = _read_layer(path, "polygon")
    polys = []
    for blob in wkb:
        geom = shapely.from_wkb(blob) if blob is not None else None
        if geom is None or geom.is_empty:
            continue
        geom = shapely.force_2d(geom)
        if not geom.is_valid:
            geom = shapely.make_valid(geom)
        polys += _polygon_parts(geom)
    return polys, crs


def read_footprints(path, id_field: str = "id") -> Footprints:
    """The footprints of ``path``; :class:`InputDataError` naming the file when it cannot be read, has no
    ``id_field``, repeats an id or holds no polygon."""
    import shapely

    path = pathlib.Path(path)
    fields, values, wkb, crs = _read_layer(path, "footprint")
    if id_field not in fields:
        raise InputDataError(f"{path}: no field {id_field!r} to identify the footprints (fields: "
                             f"{', '.join(fields) or 'none'}); name one with --footprint-id")
    raw_ids = values[fields.index(id_field)]
    out = Footprints([], [], crs, str(path))
    seen = set()
    for k, (fid, blob) in enumerate(zip(raw_ids, wkb)):
        if fid is None or (isinstance(fid, float) and not np.isfinite(fid)):
            raise InputDataError(f"{path}: feature {k} has no {id_field!r}")
        fid = str(int(fid)) if isinstance(fid, (float, np.floating)) and float(fid).is_integer() else str(fid)
        if fid in seen:
            raise InputDataError(f"{path}: the id {fid!r} ({id_field}) appears more than once")
        seen.add(fid)
        geom = shapely.from_wkb(blob) if blob is not None else None
        if geom is None or geom.is_empty:
            out.left_out[fid] = "no geometry"
            continue
        geom = shapely.force_2d(geom)
        if not geom.is_valid:
            why = shapely.is_valid_reason(geom)
            geom = shapely.make_valid(geom)
            out.repaired[fid] = f"repaired: {why}"
        poly = _polygonal(geom)
        if poly is None:
            out.left_out[fid] = f"not a polygon ({geom.geom_type})"
            continue
        if getattr(geom, "geoms", None) is not None and len(geom.geoms) > 1:
            out.repaired[fid] = out.repaired.get(fid, "repaired") + f"; {len(geom.geoms)} pieces, the largest kept"
        out.ids.append(fid)
        out.polygons.append(poly)
    if not out.ids:
        raise InputDataError(f"{path}: no polygon footprints ({len(out.left_out)} features without one)")
    return out


def describe_footprints(fp: Footprints) -> str:
    return (f"{fp.path}: {len(fp)} footprints in {crs_label(fp.crs)}"
            + (f", {len(fp.repaired)} repaired" if fp.repaired else "")
            + (f", {len(fp.left_out)} left out" if fp.left_out else ""))
