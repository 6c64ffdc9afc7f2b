import numpy as np
import pytest

from gsrecon.core.errors import InputDataError, ShapeError
from gsrecon.core.frames import RasterGrid, camera_center, intrinsics, look_at, pixel_rays, project


def test_raster_pixel_centres_hand_case():
    g = RasterGrid(x0=100.0, y0=50.0, gsd_m=0.5, width=4, height=3)
    x, y = g.pixel_to_world(0, 0)
    assert (x, y) == (100.25, 49.75)
    x, y = g.pixel_to_world(3, 2)
    assert (x, y) == (101.75, 48.75)
    assert g.bounds == (100.0, 48.5, 102.0, 50.0)
    col, row, inside = g.world_to_index(np.array([100.01, 101.99, 99.9]), np.array([49.99, 48.51, 49.0]))
    assert col.tolist()[:2] == [0, 3] and row.tolist()[:2] == [0, 2]
    assert inside.tolist() == [True, True, False]


def test_raster_round_trip_and_covering():
    g = RasterGrid.covering(-10.2, -5.1, 10.3, 5.05, 0.1)
    eps = 1e-9  # pixel edges land on multiples of gsd up to float rounding
    assert g.x0 <= -10.2 + eps and g.bounds[2] >= 10.3 - eps and g.bounds[1] <= -5.1 + eps and g.y0 >= 5.05 - eps
    assert g.width == 205 and g.height == 102
    c, r = np.random.default_rng(0).uniform(0, 50, (2, 100))
    x, y = g.pixel_to_world(c, r)
    c2, r2 = g.world_to_pixel(x, y)
    np.testing.assert_allclose(c2, c, atol=1e-9)
    np.testing.assert_allclose(r2, r, atol=1e-9)


def test_raster_rejects_bad_grid():
    with pytest.raises(InputDataError):
        RasterGrid(0, 0, 0.0, 10, 10)
    with pytest.raises(InputDataError):
        RasterGrid(0, 0, 1.0, 0, 10)


def test_look_at_opencv_axes_and_projection():
    K = intrinsics(100.0, 100.0, 32.0, 24.0)
    vm = look_at([0, 0, 10], [0, 0, 0], up=[0, 1, 0])  # nadir, north up
    np.testing.assert_allclose(camera_center(vm), [0, 0, 10], atol=1e-12)
    uv, z = project(np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]), vm, K)
    np.testing.assert_allclose(z, [10, 10, 10])
    # image centre; east is +u (right); north is -v (up)
    np.testing.assert_allclose(uv[0], [32, 24])
    np.testing.assert_allclose(uv[1], [42, 24])
    np.testing.assert_allclose(uv[2], [32, 14])


def test_pixel_rays_hit_pixel_centres():
    K = intrinsics(80.0, 80.0, 20.0, 15.0)
    vm = look_at([1, 2, 3], [4, 9, -1], up=[0, 0, 1])
    o, d = pixel_rays(vm, K, 40, 30)
    pts = o.reshape(-1, 3) + 7.0 * d.reshape(-1, 3)
    uv, _ = project(pts, vm, K)
    vv, uu = np.meshgrid(np.arange(30) + 0.5, np.arange(40) + 0.5, indexing="ij")
    np.testing.assert_allclose(uv, np.stack([uu.ravel(), vv.ravel()], 1), atol=1e-9)


def test_project_shape_error():
    with pytest.raises(ShapeError, match=r"points must be \[N, 3\], got \[4, 2\]"):
        project(np.zeros((4, 2)), np.eye(4), np.eye(3))
