"""The web viewer: its tiles valid and placed (a run without a CRS at the default place, a projected CRS where
it is), its page free of external requests, CesiumJS missing said clearly, and the site loaded in Debian's
Chromium: a screenshot with the buildings' colour where they project, no request beyond localhost, no
console error, and a click that names the building."""

import json
import os
import re
import struct

import numpy as np
import pytest
from pyproj import CRS, Transformer

from gsrecon.cli import main
from gsrecon.core.errors import InputDataError
from gsrecon.pipeline.run import load_run_config, run
from gsrecon.viewer import browser
from gsrecon.viewer.place import DEFAULT_ORIGIN, Placement
from gsrecon.viewer.serve import SiteServer
from gsrecon.viewer.config import cesium_missing, find_cesium
from gsrecon.viewer.tiles import SURFACE_RGBA
from helpers import RUN_FOAM

NO_CESIUM = cesium_missing()


def _glb_json(path):
    data = path.read_bytes()
    assert data[:4] == b"glTF" and struct.unpack_from("<I", data, 8)[0] == len(data)
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


@pytest.fixture(scope="module")
def site(tiny_run):
    if NO_CESIUM:
        if os.environ.get("CI") or os.environ.get("GSRECON_REQUIRE_BROWSER"):
            pytest.fail(f"the viewer must be tested here: {NO_CESIUM}")
        pytest.skip(NO_CESIUM)
    return tiny_run / "viewer"


def test_viewer_tiles_are_valid_and_placed_at_the_default_origin(site, tiny_run):
    doc = json.loads((site / "site.json").read_text())
    assert "default place" in doc["placement"]              # the tiny town has no geographic CRS
    buildings = [lyr for lyr in doc["layers"] if lyr.get("features")]
    assert buildings and buildings[0]["url"] == "tiles/buildings/tileset.json"
    n = json.loads((tiny_run / "buildings" / "manifest.json").read_text())["summary"]["models"]
    assert len(buildings[0]["features"]) == n
    ts = json.loads((site / buildings[0]["url"]).read_text())
    assert ts["asset"]["version"] == "1.1" and len(ts["root"]["boundingVolume"]["box"]) == 12
    m = np.asarray(ts["root"]["transform"]).reshape(4, 4).T          # column-major
    lon, lat, h = Transformer.from_crs(4978, 4979, always_xy=True).transform(*m[:3, 3])
    assert (lon, lat) == pytest.approx(DEFAULT_ORIGIN, abs=1e-9) and abs(h) < 1e-3
    up = m[:3, 2]
    assert up @ (m[:3, 3] / np.linalg.norm(m[:3, 3])) == pytest.approx(1.0, abs=5e-3)   # z up (geodetic)
    gltf = _glb_json(site / "tiles" / "buildings" / ts["root"]["content"]["uri"])
    prim = gltf["meshes"][0]["primitives"][0]
    assert prim["extensions"]["EXT_mesh_features"]["featureIds"][0]["featureCount"] == n
    assert gltf["extensions"]["EXT_structural_metadata"]["propertyTables"][0]["count"] == n
    assert "KHR_materials_unlit" in gltf["materials"][0]["extensions"]
    for layer in doc["layers"]:
        target = site / layer["url"]
        assert target.is_file(), layer
        if layer["kind"] == "imagery":
            w, s, e, nn = layer["rect"]
            assert w < DEFAULT_ORIGIN[0] < e and s < DEFAULT_ORIGIN[1] < nn
    overlays = {lyr["url"] for lyr in doc["layers"] if lyr["kind"] == "imagery"}
    assert overlays == {"overlays/ortho.png"} | ({"overlays/ratio_270.png"} if RUN_FOAM else set())
    for page in ("index.html", "app.js"):
        assert not re.search(r"https?://", (site / page).read_text()), page
    assert (site / "Cesium" / "Cesium.js").is_file()


def test_placement_of_a_projected_crs_keeps_distances_and_round_trips():
    crs = CRS.from_epsg(2056)
    centre = (2683000.0, 1247000.0)
    p = Placement(crs, centre, z0=400.0)
    assert p.georeferenced and "placed by its CRS" in p.note()
    xyz = np.array([[centre[0], centre[1], 400.0], [centre[0] + 100, centre[1], 400.0],
                    [centre[0], centre[1] + 100, 420.0]])
    enu = p.to_enu(xyz)
    assert enu[0] == pytest.approx([0, 0, 0], abs=1e-6)
    assert np.linalg.norm(enu[1] - enu[0]) == pytest.approx(100, rel=2e-3)     # LV95's scale error is small
    assert enu[2, 2] == pytest.approx(20, abs=0.01) and enu[2, 1] == pytest.approx(100, rel=2e-3)
    xy = np.array([[centre[0] + 37.5, centre[1] - 12.25]])
    # there and back through WGS 84 (pyproj's CH1903+ datum shift is not exactly invertible: ~1 mm), far
    # below an overlay's pixel
    assert p.from_lonlat(p.lonlat(xy)) == pytest.approx(xy, abs=0.01)
    local = Placement(None, (10.0, 20.0), z0=1.0)
    far = np.array([[60.0, -5.0]])
    assert local.from_lonlat(local.lonlat(far)) == pytest.approx(far, abs=1e-4)


def test_missing_cesium_is_a_clear_error_and_the_run_says_why_it_skipped(tmp_path, tiny_run, capsys, monkeypatch):
    with pytest.raises(InputDataError, match="npm install cesium"):
        find_cesium(str(tmp_path / "nowhere"))
    assert main(["viewer", str(tiny_run), "--out", str(tmp_path / "site"), "--cesium", str(tmp_path), "-q"]) == 2
    assert "CesiumJS not found" in capsys.readouterr().err
    monkeypatch.setenv("GSRECON_CESIUM", str(tmp_path / "nowhere"))
    rows = run(load_run_config(None, {"stages": ["viewer"]}), tmp_path / "run")
    assert rows[0]["status"].startswith("skipped: CesiumJS not found")


def _browser_or_skip():
    why = browser.missing()
    if why:
        if os.environ.get("CI") or os.environ.get("GSRECON_REQUIRE_BROWSER"):
            pytest.fail(f"the browser test must run here: {why}")
        pytest.skip(why)


@pytest.fixture(scope="module")
def loaded(site):
    """The site served on a free port and loaded once in Chromium: (page load, the server's request log)."""
    _browser_or_skip()
    server = SiteServer(site).start()
    try:
        page = browser.load(server.url, timeout_s=240)
    finally:
        server.stop()
    return page, server


def test_viewer_in_chromium_shows_the_buildings_offline(loaded):
    page, server = loaded
    assert page.title == "READY", (page.title, page.console)
    img = page.image.astype(int)
    assert img.shape[:2] == (720, 1280)
    assert img.std() > 20                                             # not a blank screenshot
    # the roofs' colour (shaded between SHADE_MIN and 1 of it) at the probes on the roofs in view
    roof = np.array(SURFACE_RGBA["RoofSurface"][:3])
    panel = page.state["panel"]
    probes = [q for q in page.state["probes"] if 3 <= q["x"] < 1277 and 3 <= q["y"] < 717
              and not (panel["left"] <= q["x"] <= panel["right"] and panel["top"] <= q["y"] <= panel["bottom"])]
    assert len(probes) >= 3, page.state
    def roof_coloured(image, q) -> bool:
        x, y = int(q["x"]), int(q["y"])
        ratio = image[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3) / roof
        return bool(((ratio.min(axis=1) > 0.5) & (ratio.max(axis=1) < 1.15) & (np.ptp(ratio, axis=1) < 0.25))
                    .mean() > 0.5)

    hits = sum(roof_coloured(img, q) for q in probes)
    assert hits >= 0.8 * len(probes), (hits, len(probes))
    # the colour is the buildings': the same view without them has it at none of the points
    assert page.without_buildings is not None
    assert sum(roof_coloured(page.without_buildings.astype(int), q) for q in probes) == 0
    assert server.requests and all(r["status"] == 200 for r in server.requests), server.requests
    assert all(r["host"].startswith("127.0.0.1:") for r in server.requests)
    outside = [u for u in page.urls if not u.startswith((server.url, "data:", "blob:"))]
    assert not outside, outside
    errors = [c for c in page.console if c["level"] == "SEVERE"]
    assert not errors, errors


def test_a_click_on_a_building_names_it(loaded, site):
    page, _ = loaded
    features = json.loads((site / "site.json").read_text())["layers"][0]["features"]
    probes, picked = page.state["probes"], page.picked
    assert len(picked) == len(probes) + 1
    named = [q for q, p in zip(probes, picked) if p is not None and p == features[q["index"]]]
    assert len(named) >= 0.8 * len(probes), (probes, picked)
    assert picked[-1] is None                                         # the sky is no building
