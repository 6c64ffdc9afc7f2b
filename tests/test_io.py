import numpy as np
import pytest

from gsrecon.core.crs import parse_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io import atomic_path, read_json, write_json
from gsrecon.core.io.clouds import PointCloud, read_cloud, read_las, read_ply, write_cloud, write_las, write_ply
from gsrecon.core.io.rasters import read_geotiff, read_image, read_raster, write_geotiff, write_image
from tolerances import tol


def cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return PointCloud(rng.uniform(-100, 100, (n, 3)) + [2_600_000.0, 1_200_000.0, 400.0],
                      {"rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
                       "classification": rng.integers(1, 7, n).astype(np.uint8),
                       "n_views": rng.integers(0, 9, n).astype(np.uint16)})


def test_ply_round_trip_keeps_float64(tmp_path):
    c = cloud()
    write_ply(tmp_path / "a.ply", c)
    r = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(r.xyz, c.xyz)  # georeferenced coordinates survive exactly
    for k in c.fields:
        np.testing.assert_array_equal(r.fields[k], c.fields[k])


def test_las_round_trip_mm(tmp_path):
    c = cloud()
    write_las(tmp_path / "a.las", c)
    r = read_las(tmp_path / "a.las")
    np.testing.assert_allclose(r.xyz, c.xyz, atol=tol("las_mm"))
    np.testing.assert_array_equal(r.fields["classification"], c.fields["classification"])
    np.testing.assert_array_equal(r.fields["rgb"], c.fields["rgb"])


def test_cloud_format_errors(tmp_path):
    with pytest.raises(InputDataError, match="unknown point cloud format"):
        write_cloud(tmp_path / "a.xyz", cloud())
    with pytest.raises(InputDataError, match="file not found"):
        read_cloud(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply")
    with pytest.raises(InputDataError, match="bad.ply"):
        read_cloud(bad)


def test_geotiff_round_trip(tmp_path):
    g = RasterGrid(x0=2600000.0, y0=1200100.0, gsd_m=0.25, width=7, height=5)
    rgb = np.random.default_rng(1).integers(0, 256, (5, 7, 3)).astype(np.uint8)
    write_geotiff(tmp_path / "o.tif", rgb, g, crs=parse_crs("EPSG:2056"))
    r = read_geotiff(tmp_path / "o.tif")
    np.testing.assert_array_equal(r.array, rgb)
    assert r.grid == g and r.crs.to_epsg() == 2056 and r.valid is None
    dsm = np.random.default_rng(2).normal(size=(5, 7)).astype(np.float32)
    dsm[0, 0] = np.nan
    write_geotiff(tmp_path / "d.tif", dsm, g, crs=None, nodata=float("nan"))
    r = read_raster(tmp_path / "d.tif")
    np.testing.assert_array_equal(r.array, dsm)
    assert r.crs is None and np.isnan(r.nodata) and r.valid.sum() == dsm.size - 1 and not r.valid[0, 0]


def test_geotiff_shape_mismatch_and_plain_tiff(tmp_path):
    g = RasterGrid(0, 10, 1.0, 4, 4)
    with pytest.raises(InputDataError, match="does not match grid"):
        write_geotiff(tmp_path / "x.tif", np.zeros((3, 4)), g, crs=None)
    import rasterio

    with rasterio.open(tmp_path / "plain.tif", "w", driver="GTiff", width=4, height=4, count=1, dtype="uint8") as ds:
        ds.write(np.full((1, 4, 4), 7, np.uint8))
    with pytest.raises(InputDataError, match="plain.tif: the TIFF has no georeferencing"):
        read_geotiff(tmp_path / "plain.tif")
    assert (read_image(tmp_path / "plain.tif") == 7).all()      # its pixels still read (a label mask)


def test_image_with_sidecar(tmp_path):
    img = np.random.default_rng(3).integers(0, 256, (6, 8, 3)).astype(np.uint8)
    write_image(tmp_path / "o.png", img)
    with pytest.raises(InputDataError, match="no georeferencing"):
        read_raster(tmp_path / "o.png")
    write_json(tmp_path / "o.json", {"x0": 0, "y0": 6, "gsd_m": 1, "width": 8, "height": 6})
    np.testing.assert_array_equal(read_raster(tmp_path / "o.png").array, img)
    write_json(tmp_path / "o.json", {"x0": 0, "y0": 6, "gsd_m": 1, "width": 9, "height": 6})
    with pytest.raises(InputDataError, match="9x6"):
        read_raster(tmp_path / "o.png")
    (tmp_path / "broken.png").write_bytes(b"garbage")
    with pytest.raises(InputDataError, match="broken.png: not a readable image"):
        read_image(tmp_path / "broken.png")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert read_json(target) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_read_json_errors(tmp_path):
    (tmp_path / "b.json").write_text("{")
    with pytest.raises(InputDataError, match="b.json: not valid JSON"):
        read_json(tmp_path / "b.json")
