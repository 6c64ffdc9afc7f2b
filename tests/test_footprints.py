"""User footprints (``gsrecon buildings --footprints``): every footprint gets a model within it or a reason,
the id is kept, and bad footprint files are clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from gsrecon.cli import main
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.vectors import read_footprints
from test_vegetation import site_las

E0, N0 = 2_600_000.0, 1_200_000.0      # the site's LV95 offset
ROOFS = {"B-1": [(8, 10), (22, 10), (22, 19), (8, 19)], "B-2": [(34, 36), (50, 36), (50, 46), (34, 46)],
         "empty": [(2, 50), (10, 50), (10, 58), (2, 58)]}          # a footprint over bare ground


def geojson(path, rings: dict, *, crs="EPSG:2056", id_field="id"):
    code = crs.split(":")[1] if crs else None
    fc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {id_field: fid, "use": "house"},
         "geometry": {"type": "Polygon", "coordinates": [[[x + E0, y + N0] for x, y in ring + ring[:1]]]}}
        for fid, ring in rings.items()]}
    if code:
        fc["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{code}"}}
    path.write_text(json.dumps(fc))
    return path


def test_each_footprint_gets_a_model_within_it_or_a_reason(tmp_path):
    cloud = site_las(tmp_path / "site.las")
    fps = geojson(tmp_path / "fp.geojson", ROOFS)
    out = tmp_path / "out"
    assert main(["buildings", str(cloud), "--out", str(out), "--footprints", str(fps), "-q"]) == 0
    feats = {f["properties"]["id"]: f for f in json.loads((out / "footprints.geojson").read_text())["features"]}
    assert set(feats) == set(ROOFS)
    assert feats["empty"]["properties"]["model"] is False
    assert "too few points" in feats["empty"]["properties"]["status"]
    city = json.loads((out / "buildings.city.json").read_text())
    ids = {b["attributes"]["footprint_id"] for b in city["CityObjects"].values() if "footprint_id" in b.get(
        "attributes", {})}
    assert ids == {"B-1", "B-2"}
    given = shapely.union_all([shapely.Polygon([(x + E0, y + N0) for x, y in ROOFS[k]]) for k in ("B-1", "B-2")])
    modelled = shapely.union_all([shapely.geometry.shape(feats[k]["geometry"]) for k in ("B-1", "B-2")])
    assert given.intersection(modelled).area / given.union(modelled).area >= 0.98


def test_footprints_in_a_geopackage_with_another_id_field(tmp_path):
    import pyogrio.raw

    cloud = site_las(tmp_path / "site.las")
    gpkg = tmp_path / "cadastre.gpkg"
    geoms = [shapely.to_wkb(shapely.Polygon([(x + E0, y + N0) for x, y in ROOFS[k]])) for k in ("B-1", "B-2")]
    pyogrio.raw.write(str(gpkg), np.array(geoms, dtype=object), [np.array([101, 102])], ["egid"],
                  geometry_type="Polygon", crs="EPSG:2056", driver="GPKG")
    fps = read_footprints(gpkg, "egid")
    assert fps.ids == ["101", "102"] and fps.crs.to_epsg() == 2056
    out = tmp_path / "out"
    assert main(["buildings", str(cloud), "--out", str(out), "--footprints", str(gpkg), "--footprint-id", "egid",
                 "-q"]) == 0
    feats = json.loads((out / "footprints.geojson").read_text())["features"]
    assert sorted(f["properties"]["footprint_id"] for f in feats if f["properties"]["model"]) == ["101", "102"]


def test_bad_footprint_files_are_clear_errors(tmp_path, capsys):
    cloud = site_las(tmp_path / "site.las")
    other = geojson(tmp_path / "utm.geojson", ROOFS, crs="EPSG:32632")
    rc = main(["buildings", str(cloud), "--out", str(tmp_path / "a"), "--footprints", str(other), "-q"])
    err = capsys.readouterr().err
    assert rc != 0 and "utm.geojson is in EPSG:32632" in err and "Traceback" not in err
    assert not (tmp_path / "a" / "buildings.city.json").exists()
    no_id = geojson(tmp_path / "noid.geojson", ROOFS, id_field="name")
    rc = main(["buildings", str(cloud), "--out", str(tmp_path / "b"), "--footprints", str(no_id), "-q"])
    err = capsys.readouterr().err
    assert rc != 0 and "noid.geojson: no field 'id'" in err and "name" in err
    (tmp_path / "junk.geojson").write_text("{not json")
    with pytest.raises(InputDataError, match="junk.geojson: not a readable vector file"):
        read_footprints(tmp_path / "junk.geojson")
    twice = geojson(tmp_path / "twice.geojson", {"a": ROOFS["B-1"]})
    data = json.loads(twice.read_text())
    data["features"] *= 2
    twice.write_text(json.dumps(data))
    with pytest.raises(InputDataError, match="the id 'a' \\(id\\) appears more than once"):
        read_footprints(twice)


def test_a_self_intersecting_footprint_is_repaired_and_reported(tmp_path):
    bow = {"bow": [(0, 0), (10, 10), (10, 0), (0, 10)], "ok": [(20, 0), (30, 0), (30, 10), (20, 10)]}
    fps = read_footprints(geojson(tmp_path / "bow.geojson", bow))
    assert fps.ids == ["bow", "ok"] and "Self-intersection" in fps.repaired["bow"] and "ok" not in fps.repaired
    assert fps.polygons[0].is_valid and fps.polygons[0].area == pytest.approx(25.0)   # one of the two triangles


def test_a_geojson_without_crs_over_projected_coordinates_has_no_crs(tmp_path):
    fps = read_footprints(geojson(tmp_path / "nocrs.geojson", ROOFS, crs=None))
    assert fps.crs is None and len(fps) == 3
