"""Files as users have them, made here: GeoTIFFs as GDAL writes them (JPEG, LZW, ZSTD, WebP, BigTIFF, COG,
nodata, masks, PixelIsPoint), a LAS 1.4 with a WKT VLR, extra bytes and GPS time, photos with EXIF GPS and DJI
XMP; what goes in comes out, and bad inputs are named."""

import json

import numpy as np
import pytest

from gsrecon.cli import main
from gsrecon.core.crs import (SFM_ARBITRARY, SYNTH_TOWN, common_crs, parse_crs, read_sidecar, require_metric,
                              same_crs, transform_points, utm_crs, write_sidecar)
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.clouds import PointCloud, read_cloud, read_las, write_las, write_ply
from gsrecon.core.io.photos import Photo, read_photo
from gsrecon.core.io.rasters import GeoTiffReader, geotiff_info, read_geotiff, write_geotiff
from gsrecon.sfm.colmap import gps_centres

LV95 = "EPSG:2056"
GRID = RasterGrid(x0=2_679_062.5, y0=1_248_000.0, gsd_m=0.5, width=300, height=200)


def orthophoto(seed=0):
    """A smooth RGB image (JPEG and WebP compress it with small errors)."""
    yy, xx = np.mgrid[0:GRID.height, 0:GRID.width]
    rng = np.random.default_rng(seed)
    img = np.stack([128 + 60 * np.sin(xx / 17.0 + k) * np.cos(yy / 23.0 - k) for k in range(3)], axis=-1)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def gdal_tiff(path, array, *, crs=LV95, transform=None, nodata=None, driver="GTiff", **options):
    """A GeoTIFF written by GDAL itself (rasterio), with the creation options a user's tool would use."""
    import rasterio
    from rasterio.transform import Affine

    bands = array[None] if array.ndim == 2 else np.moveaxis(array, -1, 0)
    t = transform or Affine(GRID.gsd_m, 0, GRID.x0, 0, -GRID.gsd_m, GRID.y0)
    with rasterio.open(str(path), "w", driver=driver, width=array.shape[1], height=array.shape[0],
                       count=len(bands), dtype=array.dtype.name, crs=crs, transform=t, nodata=nodata,
                       **options) as ds:
        ds.write(bands)
    return path


@pytest.mark.parametrize("name, options, mean_error", [
    ("jpeg_tiled_ycbcr", dict(compress="JPEG", photometric="YCBCR", tiled=True, blockxsize=128, blockysize=128), 3),
    ("lzw_striped", dict(compress="LZW", tiled=False), 0),
    ("deflate_bigtiff", dict(compress="DEFLATE", tiled=True, bigtiff="YES"), 0),
    ("zstd", dict(compress="ZSTD", predictor=2), 0),
    ("webp_lossless", dict(compress="WEBP", webp_lossless=True), 0),
    ("cog", dict(driver="COG", compress="JPEG", overviews="AUTO", blocksize=128), 3),
])
def test_geotiffs_as_users_have_them_read_with_grid_and_crs(tmp_path, name, options, mean_error):
    """Lossless compressions give the very pixels; JPEG's (quality 75) differ by a few grey levels on average,
    where a wrong colour space or band order would differ by tens."""
    img = orthophoto()
    path = gdal_tiff(tmp_path / f"{name}.tif", img, **options)
    r = read_geotiff(path)
    assert r.grid == GRID and same_crs(r.crs, parse_crs(LV95)) and r.array.shape == img.shape
    err = np.abs(r.array.astype(int) - img).mean()
    assert err <= mean_error if mean_error else (r.array == img).all(), (name, err)
    with GeoTiffReader(path) as reader:               # rows on demand give the same pixels
        rows, valid = reader.read(50, 90)
        np.testing.assert_array_equal(rows, r.array[50:90])
        assert valid.all()


def test_nodata_masks_and_alpha_mark_pixels_invalid(tmp_path):
    img = orthophoto()
    img[:10] = 0
    r = read_geotiff(gdal_tiff(tmp_path / "nodata.tif", img, nodata=0, compress="DEFLATE"))
    assert r.nodata == 0 and not r.valid[:10].any() and r.valid[10:].mean() > 0.99
    rgba = np.concatenate([orthophoto(), np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
    rgba[:, :20, 3] = 0
    r = read_geotiff(gdal_tiff(tmp_path / "alpha.tif", rgba, photometric="RGB", alpha="YES"))
    assert not r.valid[:, :20].any() and r.valid[:, 20:].all()
    dsm = np.full((GRID.height, GRID.width), 400.0, np.float32)
    dsm[5, 5] = np.nan
    r = read_geotiff(gdal_tiff(tmp_path / "dsm.tif", dsm, nodata=float("nan")))
    assert r.valid.sum() == dsm.size - 1 and not r.valid[5, 5]


def test_pixel_is_point_is_moved_to_pixel_corners(tmp_path):
    import rasterio
    from rasterio.transform import Affine

    path = tmp_path / "point.tif"
    with rasterio.Env(GTIFF_POINT_GEO_IGNORE=True):   # the tiepoint stored as written: pixel (0, 0)'s centre
        with rasterio.open(str(path), "w", driver="GTiff", width=4, height=3, count=1, dtype="float32", crs=LV95,
                           transform=Affine(0.5, 0, 2_600_000.0, 0, -0.5, 1_200_000.0)) as ds:
            ds.update_tags(AREA_OR_POINT="Point")
            ds.write(np.zeros((1, 3, 4), np.float32))
    grid = geotiff_info(path).grid
    assert grid.pixel_to_world(0, 0) == pytest.approx((2_600_000.0, 1_200_000.0))


def test_written_geotiffs_are_cogs_with_crs_nodata_and_overviews(tmp_path):
    import rasterio

    g = RasterGrid(x0=500_000.0, y0=5_000_000.0, gsd_m=0.1, width=1300, height=1100)
    dsm = np.random.default_rng(0).normal(50, 1, (g.height, g.width))
    dsm[:3] = np.nan
    write_geotiff(tmp_path / "dsm.tif", dsm, g, crs=utm_crs(9.0, 45.0), nodata=float("nan"))
    with rasterio.open(tmp_path / "dsm.tif") as ds:
        assert ds.crs.to_epsg() == 32632 and np.isnan(ds.nodata) and ds.compression.name == "deflate"
        assert ds.overviews(1) and ds.block_shapes[0] == (512, 512)
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
    r = read_geotiff(tmp_path / "dsm.tif")
    np.testing.assert_array_equal(r.array[3:], dsm[3:])
    assert not r.valid[:3].any() and r.grid == g
    # the synthetic town's engineering frame travels by name
    write_geotiff(tmp_path / "local.tif", np.zeros((4, 4), np.uint8), RasterGrid(0, 4, 1, 4, 4), crs=SYNTH_TOWN)
    assert same_crs(read_geotiff(tmp_path / "local.tif").crs, SYNTH_TOWN)
    assert not list(tmp_path.glob(".*")), "temporary files left behind"


def test_rasters_gsrecon_cannot_use_are_named(tmp_path):
    from rasterio.transform import Affine

    rot = gdal_tiff(tmp_path / "rotated.tif", orthophoto(), transform=Affine(0.5, 0.1, GRID.x0, 0.1, -0.5, GRID.y0))
    with pytest.raises(InputDataError, match="rotated.tif: the raster is rotated"):
        read_geotiff(rot)
    oblong = gdal_tiff(tmp_path / "oblong.tif", orthophoto(), transform=Affine(0.5, 0, GRID.x0, 0, -0.25, GRID.y0))
    with pytest.raises(InputDataError, match="oblong.tif: pixels are not square"):
        read_geotiff(oblong)
    good = gdal_tiff(tmp_path / "cut.tif", orthophoto(), compress="DEFLATE").read_bytes()
    (tmp_path / "cut.tif").write_bytes(good[:400])
    with pytest.raises(InputDataError, match="cut.tif"):
        read_geotiff(tmp_path / "cut.tif")


def test_segment_keeps_the_crs_and_warns_without_one(tmp_path, tiny_model, capsys):
    import rasterio

    src = gdal_tiff(tmp_path / "swiss.tif", orthophoto(), compress="JPEG", photometric="YCBCR", tiled=True)
    assert main(["segment", str(src), "--model", str(tiny_model), "--out", str(tmp_path / "m.tif"), "--quiet"]) == 0
    with rasterio.open(tmp_path / "m.tif") as ds:
        assert ds.crs.to_epsg() == 2056 and ds.transform.c == GRID.x0 and ds.width == GRID.width
    bare = gdal_tiff(tmp_path / "bare.tif", orthophoto(), crs=None)
    capsys.readouterr()
    assert main(["segment", str(bare), "--model", str(tiny_model), "--out", str(tmp_path / "b.tif"), "--quiet"]) == 0
    assert "bare.tif: the GeoTIFF has no CRS" in capsys.readouterr().err
    assert read_geotiff(tmp_path / "b.tif").crs is None


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """An untrained small U-Net exported to ONNX: the segmenter's IO is under test here, not its skill."""
    import torch

    from gsrecon.seg.export import export_onnx
    from gsrecon.seg.model import UNet, UNetConfig

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.onnx"
    export_onnx(UNet(UNetConfig(base_channels=4, depth=2)).eval(), path)
    return path


# ---- point clouds --------------------------------------------------------------------------------

def lidar_file(path, n=6000, seed=0, point_format=6):
    """A LAS 1.4 survey as a provider ships it: WKT CRS VLR, a private VLR and EVLR, extra bytes, GPS time, scan
    angle, point source ids; a gentle slope with one 8 m block of a building on it."""
    import laspy

    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 60, (n, 2))
    z = 400.0 + 0.02 * xy[:, 0] + rng.normal(0, 0.03, n)
    roof = (np.abs(xy[:, 0] - 30) < 8) & (np.abs(xy[:, 1] - 30) < 6)
    z[roof] += 8.0
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="reflectance", type=np.float32))
    header.offsets = [2_600_000.0, 1_200_000.0, 0.0]
    header.scales = [0.001, 0.001, 0.001]
    header.add_crs(parse_crs(LV95))
    header.vlrs.append(laspy.VLR(user_id="provider", record_id=4242, description="survey notes",
                                 record_data=b"flown 2026-05-04"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xy[:, 0] + 2_600_000.0, xy[:, 1] + 1_200_000.0, z
    las.gps_time = np.sort(rng.uniform(3e8, 3e8 + 600, n))
    las.scan_angle = rng.integers(-3000, 3000, n).astype(np.int16)
    las.point_source_id = rng.integers(1, 5, n).astype(np.uint16)
    las.intensity = rng.integers(0, 65535, n).astype(np.uint16)
    las.user_data = rng.integers(0, 255, n).astype(np.uint8)
    las.reflectance = rng.normal(-10, 2, n).astype(np.float32)
    las.classification = np.full(n, 1, np.uint8)
    las.evlrs = laspy.vlrs.vlrlist.VLRList([laspy.VLR(user_id="provider", record_id=77, description="waveform index",
                                                          record_data=b"\x01" * 70_000)])
    las.write(str(path))
    return path


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_ground_keeps_every_vlr_and_point_attribute(tmp_path, suffix):
    import laspy

    src = lidar_file(tmp_path / f"survey{suffix}")
    assert main(["ground", str(src), "--out", str(tmp_path / "g"), "--quiet"]) == 0
    a, b = laspy.read(str(src)), laspy.read(str(tmp_path / "g" / "ground.las"))
    assert b.header.point_format.id == a.header.point_format.id and b.header.version == a.header.version
    assert [(v.user_id, v.record_id, v.record_data_bytes()) for v in b.header.vlrs] == \
        [(v.user_id, v.record_id, v.record_data_bytes()) for v in a.header.vlrs]
    assert [(v.record_id, v.record_data) for v in b.evlrs] == [(77, b"\x01" * 70_000)]
    assert "reflectance" in b.point_format.extra_dimension_names
    pa, pb = a.points.array, b.points.array
    assert pa.dtype == pb.dtype and len(pa) == len(pb)
    for name in pa.dtype.names:                     # byte for byte, the classification aside
        if name != "classification":
            assert pa[name].tobytes() == pb[name].tobytes(), name
    cls = np.asarray(b.classification)
    assert (cls == 2).mean() > 0.7 and (cls == 1).sum() > 200          # the block is not ground
    assert b.header.parse_crs().to_epsg() == 2056
    assert geotiff_info(tmp_path / "g" / "dtm.tif").crs.to_epsg() == 2056


def test_clouds_carry_their_crs_through_ply_and_las(tmp_path):
    c = PointCloud(np.random.default_rng(0).uniform(0, 10, (20, 3)) + [500_000, 5_000_000, 0], crs=utm_crs(9, 45))
    write_ply(tmp_path / "c.ply", c)
    assert read_sidecar(tmp_path / "c.ply").to_epsg() == 32632 and read_cloud(tmp_path / "c.ply").crs.to_epsg() == 32632
    write_las(tmp_path / "c.laz", read_cloud(tmp_path / "c.ply"))
    assert read_las(tmp_path / "c.laz").crs.to_epsg() == 32632
    moved = read_las(lidar_file(tmp_path / "s.las", n=200))
    moved.xyz = moved.xyz + [1000.0, 0, 0]          # a registered cloud: its records follow it
    write_las(tmp_path / "moved.las", moved)
    np.testing.assert_allclose(read_las(tmp_path / "moved.las").xyz, moved.xyz, atol=1e-3)


def test_bad_clouds_are_named(tmp_path, capsys):
    src = lidar_file(tmp_path / "odd.las", n=100)
    data = bytearray(src.read_bytes())
    data[104] = 42                                   # point data format id
    src.write_bytes(bytes(data))
    with pytest.raises(InputDataError, match="odd.las: LAS point format 42 is unknown"):
        read_las(src)
    assert main(["ground", str(src), "--out", str(tmp_path / "o")]) == 2
    assert "odd.las: LAS point format 42 is unknown" in capsys.readouterr().err
    assert not (tmp_path / "o" / "ground.las").exists()


def test_a_model_nobody_placed_is_refused_by_metric_stages(tmp_path, capsys):
    c = PointCloud(np.random.default_rng(0).uniform(0, 10, (500, 3)), crs=SFM_ARBITRARY)
    write_ply(tmp_path / "dense.ply", c)
    for argv in (["ground", str(tmp_path / "dense.ply"), "--out", str(tmp_path / "g")],
                 ["buildings", str(tmp_path / "dense.ply"), "--out", str(tmp_path / "b")],
                 ["evaluate", "cloud", "--pred", str(tmp_path / "dense.ply"), "--gt", str(tmp_path / "dense.ply")]):
        assert main(argv) == 2, argv
        assert "dense.ply: the model is not georeferenced" in capsys.readouterr().err
    assert not (tmp_path / "g").exists() and not (tmp_path / "b").exists()
    with pytest.raises(InputDataError, match="geographic"):
        require_metric(parse_crs("EPSG:4326"), "gps.ply", "ground filtering")


def test_inputs_in_two_crss_are_an_error_naming_both(tmp_path, capsys):
    with pytest.raises(InputDataError, match=r"a.las is in EPSG:2056 .* but b.tif is in EPSG:32632"):
        common_crs({"a.las": parse_crs(LV95), "b.tif": parse_crs("EPSG:32632"), "c.ply": None})
    assert common_crs({"a": parse_crs(LV95), "b": None}).to_epsg() == 2056
    assert common_crs({"a": parse_crs(LV95), "b": parse_crs("EPSG:32632")}, target="EPSG:32632").to_epsg() == 32632
    assert same_crs(parse_crs("EPSG:2056+5728"), parse_crs(LV95))      # heights aside, the same plane
    src = lidar_file(tmp_path / "survey.las", n=500)
    mask = np.zeros((20, 20), np.uint8)
    write_geotiff(tmp_path / "trees.tif", mask, RasterGrid(2_600_000.0, 1_200_060.0, 3.0, 20, 20),
                  crs=parse_crs("EPSG:32632"))
    assert main(["buildings", str(src), "--tree-mask", str(tmp_path / "trees.tif"), "--out",
                 str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "survey.las is in EPSG:2056" in err and "trees.tif is in EPSG:32632" in err
    assert not (tmp_path / "b" / "ground").exists(), "the ground ran before the inputs were checked"
    write_sidecar(tmp_path / "x.ply", None)
    assert read_sidecar(tmp_path / "x.ply") is None


# ---- photos ---------------------------------------------------------------------------------------

def _dms(value):
    from fractions import Fraction

    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = Fraction((value - d - m / 60) * 3600).limit_denominator(10_000)
    return (Fraction(d), Fraction(m), s)


def photo_with_gps(path, lat, lon, alt, *, image=None, xmp=True, focal_35mm=20, pitch_deg=-89.9):
    """A JPEG (``image``'s pixels, or noise) with the EXIF a DJI drone writes (GPS, focal lengths) and,
    optionally, DJI's XMP."""
    from PIL import Image

    if image is None:
        image = Image.fromarray(np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    exif = Image.Exif()
    exif[0x010F], exif[0x0110], exif[0x0112] = "DJI", "FC300S", 1
    gps = exif.get_ifd(0x8825)
    gps.update({1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon),
                5: b"\x00", 6: alt})
    sub = exif.get_ifd(0x8769)
    sub.update({0x920A: 3.61, 0xA405: int(round(focal_35mm))})
    packet = (b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
              b'<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
              b'drone-dji:AbsoluteAltitude="+198.31" drone-dji:RelativeAltitude="+39.80" '
              b'drone-dji:GimbalYawDegree="+45.00" drone-dji:GimbalPitchDegree="%+.2f" '
              b'drone-dji:GimbalRollDegree="+0.00"/></rdf:RDF></x:xmpmeta>' % pitch_deg)
    image.save(path, exif=exif, quality=95, **({"xmp": packet} if xmp else {}))
    return path


def test_exif_gps_and_dji_xmp_are_read(tmp_path):
    p = read_photo(photo_with_gps(tmp_path / "DJI_0018.JPG", 46.842607, -91.994560, 198.309))
    assert p.lat_deg == pytest.approx(46.842607, abs=1e-6) and p.lon_deg == pytest.approx(-91.994560, abs=1e-6)
    assert p.alt_m == pytest.approx(198.309) and p.has_gps and (p.width, p.height) == (320, 240)
    assert p.rel_alt_m == pytest.approx(39.8) and p.gimbal_pitch_deg == pytest.approx(-89.9)
    assert p.gimbal_yaw_deg == pytest.approx(45.0) and p.focal_mm == pytest.approx(3.61)
    assert p.focal_px() == pytest.approx(20 / 36 * 320) and p.make == "DJI"
    centres, crs = gps_centres([p])
    assert crs.to_epsg() == 32615                   # Brighton, Minnesota: UTM zone 15 north
    x, y, z = centres["DJI_0018.JPG"]
    assert 500_000 < x < 600_000 and 5_100_000 < y < 5_200_000 and z == pytest.approx(198.309)
    assert gps_centres([p], "EPSG:26915")[1].to_epsg() == 26915         # --crs chooses another
    with pytest.raises(InputDataError, match="geographic"):
        gps_centres([p], "EPSG:4326")
    bare = read_photo(photo_with_gps(tmp_path / "b.jpg", 1, 1, 1, xmp=False))
    assert bare.rel_alt_m is None and bare.has_gps
    cut = tmp_path / "cut.jpg"
    cut.write_bytes((tmp_path / "b.jpg").read_bytes()[:300])
    with pytest.raises(InputDataError, match="cut.jpg: not a readable image"):
        read_photo(cut)
    assert utm_crs(-0.1, -33.0).to_epsg() == 32730 and utm_crs(179.9, 10).to_epsg() == 32660


DRONE_OFFSET = np.array([465_000.0, 5_250_000.0, 400.0])     # the tiny town put near Zurich, in UTM 32N


def lens_distorted(image: np.ndarray, K, k1: float) -> np.ndarray:
    """``image`` (a pinhole camera ``K``) as a lens with radial distortion ``k1`` would have taken it: the
    pixel at distorted normalised coordinates x_d shows the pinhole ray x_u with x_d = x_u (1 + k1 |x_u|^2)
    (COLMAP's convention: pixel centres at +0.5)."""
    import cv2

    h, w = image.shape[:2]
    f, cx, cy = K[0][0], K[0][2], K[1][2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    xd, yd = (u - cx) / f, (v - cy) / f
    xu, yu = xd.copy(), yd.copy()
    for _ in range(20):                                   # invert the distortion by fixed-point iteration
        s = 1 + k1 * (xu ** 2 + yu ** 2)
        xu, yu = xd / s, yd / s
    mx, my = (f * xu + cx - 0.5).astype(np.float32), (f * yu + cy - 0.5).astype(np.float32)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def drone_photos(town, folder, k1: float = 0.0):
    """The town's photos as a drone would leave them: no cameras.json, no control points, the GPS of each
    camera centre in its EXIF (the town at ``DRONE_OFFSET``), optionally through a lens with distortion
    ``k1``."""
    from PIL import Image
    from pyproj import Transformer

    to_geo = Transformer.from_crs(utm_crs(8.5, 47.4), "EPSG:4326", always_xy=True)
    cams = json.loads((town / "cameras.json").read_text())
    folder.mkdir()
    focal_35mm = cams["K"][0][0] / max(cams["width"], cams["height"]) * 36   # what EXIF would say
    for im in cams["images"]:
        x, y, z = np.asarray(im["gps"]) + DRONE_OFFSET
        lon, lat = to_geo.transform(x, y)
        pixels = np.asarray(Image.open(town / "images" / im["name"]))
        if k1:
            pixels = lens_distorted(pixels, cams["K"], k1)
        photo_with_gps(folder / im["name"], lat, lon, z, image=Image.fromarray(pixels), focal_35mm=focal_35mm,
                       pitch_deg=-90.0 if im["kind"] == "nadir" else -55.0)
    return folder


def test_sfm_of_photos_with_gps_is_placed_in_utm(tiny_town, tmp_path):
    """The tiny town's photos as a drone would leave them: no cameras.json, no control points, the GPS of
    each camera centre in its EXIF (the town put near Zurich)."""
    from gsrecon.sfm import run_sfm

    utm = utm_crs(8.5, 47.4)
    cams = json.loads((tiny_town / "cameras.json").read_text())
    images = drone_photos(tiny_town, tmp_path / "photos")
    offset = DRONE_OFFSET
    res = run_sfm(images, tmp_path / "sfm")
    info = json.loads((tmp_path / "sfm" / "sfm.json").read_text())
    geo = info["georeferencing"]
    assert res.georef_method == "camera_centres" and geo["centres_from"] == "exif_gps"
    assert parse_crs(info["crs"]).to_epsg() == utm.to_epsg() and "EPSG:32632" in geo["crs"]
    assert geo["rmse_m"] < 3.0 and len(geo["camera_residuals_m"]) == res.n_registered
    assert read_sidecar(tmp_path / "sfm" / "points.ply").to_epsg() == utm.to_epsg()
    lens = info["intrinsics"]             # the obliques determine the focal length: refined from the EXIF prior
    assert not lens["focal_fixed"] and "oblique" in lens["focal_rule"]
    assert lens["focal_prior_px"] == pytest.approx(cams["K"][0][0], rel=0.02)
    assert abs(lens["focal_change"]) < 0.03
    true = {im["name"]: np.asarray(im["center"]) + offset for im in cams["images"]}
    from gsrecon.sfm.colmap import load_model

    rec, _ = load_model(tmp_path / "sfm")
    err = [np.linalg.norm(im.projection_center() - true[im.name]) for im in rec.images.values() if im.has_pose]
    assert np.median(err) < 1.0                       # the GPS noise (0.5 m) averages out


def _surface_spread(sfm_dir, town) -> float:
    """How far the sparse points of a georeferenced model scatter about the town's true surface: the median
    absolute deviation of their height above the true DSM (a model placed a little high or low by the GPS
    is not counted; one bent into a bowl or a dome is)."""
    dsm = read_geotiff(town / "ortho" / "dsm.tif")
    xyz = read_cloud(sfm_dir / "points.ply").xyz - DRONE_OFFSET
    col, row, inside = dsm.grid.world_to_index(xyz[:, 0], xyz[:, 1])
    dz = xyz[inside, 2] - dsm.array[row[inside], col[inside]]
    dz = dz[np.isfinite(dz)]
    return float(np.median(np.abs(dz - np.median(dz))))


def test_photos_through_a_distorting_lens_are_calibrated_and_undistorted(tiny_town, tmp_path):
    """A real lens distorts. The tiny town's photos through a lens with radial distortion k1 = 0.08 (10 px at
    the corners): SfM calibrates the lens (``camera_model: auto`` is OPENCV for photos), every later stage
    reads pinhole images undistorted from them, and the sparse points lie on the true surface. A pinhole
    camera of the same photos bends the surface instead."""
    from gsrecon.sfm import SfmConfig, run_sfm
    from gsrecon.sfm.colmap import load_model
    from gsrecon.splat.views import load_views

    photos = drone_photos(tiny_town, tmp_path / "photos", k1=0.08)
    res = run_sfm(photos, tmp_path / "auto")
    run_sfm(photos, tmp_path / "pinhole", SfmConfig(camera_model="PINHOLE"))
    info = json.loads((tmp_path / "auto" / "sfm.json").read_text())
    lens = info["intrinsics"]
    assert lens["model"] == "OPENCV" and lens["params"][4] == pytest.approx(0.08, abs=0.02)   # k1
    und = lens["undistorted"]
    assert und["model"] == "PINHOLE" and und["images_from"] == str(photos.resolve())
    assert info["images_dir"] == str((tmp_path / "auto" / "images").resolve())
    assert (tmp_path / "auto" / "sparse_distorted").is_dir() and res.timings_s["undistortion"] >= 0
    rec, _ = load_model(tmp_path / "auto")
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    name = sorted(im.name for im in rec.images.values() if im.has_pose)[0]
    view = load_views(tmp_path / "auto", [name])[0]           # the undistorted image, at the pinhole's size
    assert (view.width, view.height) == tuple(und["size"])
    spread_auto = _surface_spread(tmp_path / "auto", tiny_town)
    spread_pinhole = _surface_spread(tmp_path / "pinhole", tiny_town)
    assert spread_auto < 0.6 * spread_pinhole, (spread_auto, spread_pinhole)


def test_control_point_marks_in_distorted_photos_meet_their_pinhole_pixels():
    import pycolmap

    from gsrecon.sfm.camera import pinhole_pixel

    cam = pycolmap.Camera(model="OPENCV", width=4000, height=3000,
                          params=[2300.0, 2300.0, 2000.0, 1500.0, 0.05, -0.01, 0.001, -0.002])
    for x, y in ((0.8, 0.6), (-0.5, 0.1), (0.0, 0.0)):
        u, v = np.asarray(cam.img_from_cam(np.array([[x, y, 1.0]])))[0][:2]     # where the lens puts that ray
        assert pinhole_pixel(cam, u, v) == pytest.approx((2300 * x + 2000, 2300 * y + 1500), abs=1e-6)
    pin = pycolmap.Camera(model="PINHOLE", width=400, height=300, params=[300.0, 300.0, 200.0, 150.0])
    assert pinhole_pixel(pin, 12.5, 7.0) == (12.5, 7.0)


def test_focal_length_is_kept_fixed_for_a_nadir_block_only():
    """Nadir photos of a flat site cannot tell focal length from flying height; obliques can."""
    from gsrecon.sfm.colmap import SfmConfig, _focal_prior

    def photos(*pitches, f35=20.0):
        return [Photo(f"p{i}.jpg", 4000, 2250, gimbal_pitch_deg=p, focal_35mm=f35) for i, p in enumerate(pitches)]

    f, fixed, why = _focal_prior(photos(-89.9, -90.0, -85.5), SfmConfig())
    assert f == pytest.approx(20 / 36 * 4000) and fixed and "nadir" in why
    f, fixed, why = _focal_prior(photos(-90.0, -60.0), SfmConfig())
    assert not fixed and "oblique" in why and "30.0 deg" in why
    assert not _focal_prior(photos(-90.0, None), SfmConfig())[1]          # a photo without gimbal angles
    assert _focal_prior(photos(-60.0), SfmConfig(refine_focal="no"))[1]
    assert not _focal_prior(photos(-90.0), SfmConfig(refine_focal="yes"))[1]
    assert _focal_prior(photos(-90.0, f35=None), SfmConfig()) == (None, False, None)


# ---- gsrecon run on the user's data -----------------------------------------------------------------

def _rows(out: str) -> dict:
    """The run table's status column by step."""
    rows = {}
    for line in out.splitlines():
        parts = line.split(None, 1)
        if len(parts) == 2 and parts[0] in ("sfm", "partition", "fit", "export", "segment", "ground", "buildings",
                                            "uav-ground", "uav-buildings", "fusion", "cfd"):
            rows[parts[0]] = parts[1]
    return rows


def test_run_on_photos_without_gps_goes_on_and_metric_stages_refuse(tiny_town, tmp_path, tiny_model, capsys):
    import shutil

    photos = tmp_path / "photos"           # the photos alone: no cameras.json, no control points, no EXIF GPS
    shutil.copytree(tiny_town / "images", photos)
    run = tmp_path / "run"
    rc = main(["run", "--images", str(photos), "--out", str(run), "-q", "--set", "fit.iterations=6",
               "--set", "fit.checkpoint_every=3", "--set", "export.source=centres", "--set", "export.min_opacity=0",
               "--set", f"segment_model={tiny_model}",
               "--set", "stages=[sfm,partition,fit,export,segment,ground,uav-ground,uav-buildings]"])
    out, err = capsys.readouterr()
    rows = _rows(out)
    assert rc == 1
    assert "THE MODEL IS NOT GEOREFERENCED" in err
    assert rows["sfm"].startswith("done") and "NOT GEOREFERENCED" in rows["sfm"]
    for step in ("partition", "fit", "export", "segment"):        # the image chain goes on
        assert rows[step].startswith("done"), (step, rows[step])
    assert rows["ground"].startswith("skipped: no lidar given (--lidar)")
    assert rows["uav-ground"].startswith("FAILED:") and "the model is not georeferenced" in rows["uav-ground"]
    assert rows["uav-buildings"].startswith("failed: no ground.las from the uav-ground step")
    info = json.loads((run / "sfm" / "sfm.json").read_text())
    assert not info["georeferenced"] and parse_crs(info["crs"]).name == SFM_ARBITRARY.name
    assert read_sidecar(run / "export" / "dense.ply").name == SFM_ARBITRARY.name
    assert not (run / "uav-ground").exists(), "a refused step leaves no folder"


def test_run_on_lidar_and_an_orthophoto_in_another_crs(tmp_path, tiny_model, capsys):
    lidar = lidar_file(tmp_path / "survey.laz", n=3000)
    ortho = gdal_tiff(tmp_path / "ortho.tif", orthophoto(), crs="EPSG:32632", compress="JPEG")
    rc = main(["run", "--lidar", str(lidar), "--ortho", str(ortho), "--out", str(tmp_path / "run"), "-q",
               "--set", f"segment_model={tiny_model}"])
    out, err = capsys.readouterr()
    rows = _rows(out)
    assert rc == 1
    for step in ("sfm", "partition", "fit", "export", "uav-ground", "uav-buildings"):
        assert rows[step].startswith("skipped: no images given (--images)"), (step, rows[step])
    assert rows["fusion"].startswith("skipped: no tls given (--tls)")
    assert rows["segment"].startswith("done") and rows["ground"].startswith("done")
    assert rows["buildings"].startswith("FAILED:")
    assert "survey.laz is in EPSG:2056" in err and "trees.tif is in EPSG:32632" in err
    assert geotiff_info(tmp_path / "run" / "segment" / "trees.tif").crs.to_epsg() == 32632
    assert read_las(tmp_path / "run" / "ground" / "ground.las").crs.to_epsg() == 2056


def test_run_names_bad_inputs(tmp_path, capsys):
    assert main(["run", "--images", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    assert "--images" in capsys.readouterr().err and "nowhere" in capsys.readouterr().err + "nowhere"
    assert main(["run", "--lidar", str(tmp_path / "none.laz"), "--out", str(tmp_path / "r")]) == 2
    assert "--lidar" in capsys.readouterr().err
    (tmp_path / "a.las").write_bytes(b"x")
    lidar = ["run", "--lidar", str(tmp_path / "a.las"), "--out", str(tmp_path / "r")]
    assert main([*lidar, "--crs", "EPSG:99999999"]) == 2
    assert "--crs" in capsys.readouterr().err
    assert main([*lidar, "--set", "stages=[synth]"]) == 2
    assert "synth" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_crs_flag_assigns_a_missing_crs_and_reprojects_a_different_one(tmp_path, capsys):
    import laspy

    src = lidar_file(tmp_path / "survey.las", n=3000)
    # reprojected: every point moved from LV95 to UTM 32N, the records' CRS VLR rewritten, the rest kept
    assert main(["ground", str(src), "--crs", "EPSG:32632", "--out", str(tmp_path / "g"), "-q"]) == 0
    assert "reprojecting the points from EPSG:2056" in capsys.readouterr().err
    a, b = laspy.read(str(src)), laspy.read(str(tmp_path / "g" / "ground.las"))
    assert b.header.parse_crs().to_epsg() == 32632
    expect = transform_points(np.column_stack([a.x, a.y, a.z]), parse_crs(LV95), parse_crs("EPSG:32632"))
    np.testing.assert_allclose(np.column_stack([b.x, b.y, b.z]), expect, atol=2e-3)
    assert 300_000 < float(np.mean(b.x)) < 500_000 and (np.asarray(b.gps_time) == np.asarray(a.gps_time)).all()
    assert geotiff_info(tmp_path / "g" / "dtm.tif").crs.to_epsg() == 32632
    # assigned: a cloud without a CRS takes the one given
    bare = read_las(src)
    write_ply(tmp_path / "bare.ply", PointCloud(bare.xyz, {}))
    assert main(["ground", str(tmp_path / "bare.ply"), "--crs", LV95, "--out", str(tmp_path / "g2"), "-q"]) == 0
    assert read_las(tmp_path / "g2" / "ground.las").crs.to_epsg() == 2056
    # a raster in another CRS is warped to the work CRS rather than refused
    from gsrecon.core.io.rasters import Raster, warp

    r = Raster(orthophoto(), GRID, parse_crs(LV95))
    w = warp(r, parse_crs("EPSG:32632"))
    assert w.crs.to_epsg() == 32632 and w.grid.gsd_m == GRID.gsd_m and w.valid.mean() > 0.5
    cx, cy = GRID.pixel_to_world(150, 100)
    (ux, uy, _), = transform_points([[cx, cy, 0.0]], parse_crs(LV95), parse_crs("EPSG:32632"))
    col, row, inside = w.grid.world_to_index(ux, uy)
    assert inside and np.abs(w.array[row, col].astype(int) - r.array[100, 150]).max() <= 25


def test_the_wind_case_is_skipped_where_the_buildings_step_made_no_solid(tmp_path):
    """A site without buildings (a beach): the buildings step writes an empty model, and the wind case, with
    nothing to flow around, is skipped with the reason instead of failing."""
    import dataclasses

    from gsrecon.core.workspace import Workspace
    from gsrecon.pipeline import RunConfig
    from gsrecon.pipeline.run import RunContext, _cfd_skip

    lidar = lidar_file(tmp_path / "survey.laz", n=100)
    cfg = RunConfig()
    cfg = dataclasses.replace(cfg, input=dataclasses.replace(cfg.input, lidar=str(lidar)))
    ws = Workspace(tmp_path / "run")
    ctx = RunContext(cfg, ws)
    assert _cfd_skip(ctx) is None                                   # no buildings step run yet: it applies
    for valid, reason in ((0, "the buildings step made no valid building solid (7 candidates)"), (3, None)):
        with ws.stage("buildings", {"valid": valid}) as st:
            st.summary.update({"models": valid, "valid": valid, "candidates": 7})
        assert _cfd_skip(ctx) == reason
