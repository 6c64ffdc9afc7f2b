"""Rasters on disk: GeoTIFF (tifffile, with GeoTIFF tags readable by GDAL), PNG/JPEG
images (OpenCV), and the JSON sidecar holding a :class:`~gsrecon.core.frames.RasterGrid`.

GeoTIFFs are written PixelIsArea with ModelTiepoint (0, 0) -> (x0, y0) and
ModelPixelScale (gsd, gsd): exactly the transform of :class:`RasterGrid`.
"""

from __future__ import annotations

import pathlib

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import atomic_path, read_json, require_file

_PIXEL_SCALE, _TIEPOINT, _GEOKEYS, _NODATA = 33550, 33922, 34735, 42113
USER_DEFINED = 32767


def write_geotiff(path, array, grid: RasterGrid, *, epsg: int | None = None, nodata: float | None = None,
                  shape: tuple | None = None, dtype=None, tile: int | None = None) -> None:
    """Write ``array`` ([H, W] or [H, W, C]) as a GeoTIFF on ``grid``; ``epsg`` None = local frame.

    ``array`` may also be an iterator of ``tile`` x ``tile`` tiles in row-major order (give ``shape``
    and ``dtype``): the raster is then written without ever being held whole.
    """
    import tifffile

    streaming = not isinstance(array, np.ndarray) and shape is not None
    if not streaming:
        array = np.asarray(array)
        shape, dtype = array.shape, array.dtype
    if tuple(shape[:2]) != (grid.height, grid.width):
        raise InputDataError(f"{path}: array {tuple(shape[:2])} does not match grid {grid.height}x{grid.width}")
    geokeys = [1, 1, 0, 3,
               1024, 0, 1, 1,  # GTModelType = projected
               1025, 0, 1, 1,  # GTRasterType = PixelIsArea
               3072, 0, 1, int(epsg) if epsg else USER_DEFINED]  # ProjectedCSType
    tags = [(_PIXEL_SCALE, "d", 3, (grid.gsd_m, grid.gsd_m, 0.0), True),
            (_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, grid.x0, grid.y0, 0.0), True),
            (_GEOKEYS, "H", len(geokeys), tuple(geokeys), True)]
    if nodata is not None:
        tags.append((_NODATA, "s", 0, str(nodata), True))
    photometric = "rgb" if len(shape) == 3 and shape[2] in (3, 4) else "minisblack"
    with atomic_path(path) as tmp:
        if streaming:
            tifffile.imwrite(str(tmp), data=array, shape=tuple(shape), dtype=dtype, photometric=photometric,
                             extratags=tags, compression="zlib", tile=(tile, tile))
        else:
            tifffile.imwrite(str(tmp), array, photometric=photometric, extratags=tags, compression="zlib")


def read_geotiff_grid(path) -> RasterGrid:
    """The :class:`RasterGrid` of a GeoTIFF, without reading its pixels."""
    import tifffile

    path = require_file(path)
    try:
        with tifffile.TiffFile(str(path)) as tif:
            page = tif.pages[0]
            tags = page.tags
            if _PIXEL_SCALE not in tags or _TIEPOINT not in tags:
                raise InputDataError(f"{path}: TIFF has no GeoTIFF transform (ModelPixelScale/ModelTiepoint)")
            sx, sy = tags[_PIXEL_SCALE].value[:2]
            tp = tags[_TIEPOINT].value
            h, w = page.shape[:2]
    except InputDataError:
        raise
    except Exception as e:
        raise InputDataError(f"{path}: not a readable TIFF ({e})") from None
    if abs(sx - sy) > 1e-9 * max(sx, sy):
        raise InputDataError(f"{path}: pixels are not square ({sx} x {sy})")
    return RasterGrid(x0=tp[3] - tp[0] * sx, y0=tp[4] + tp[1] * sy, gsd_m=float(sx), width=w, height=h)


def read_geotiff(path) -> tuple[np.ndarray, RasterGrid]:
    import tifffile

    grid = read_geotiff_grid(path)
    try:
        array = tifffile.imread(str(path))
    except Exception as e:
        raise InputDataError(f"{path}: not a readable TIFF ({e})") from None
    return array, grid


def write_image(path, array: np.ndarray, *, jpeg_quality: int = 92) -> None:
    """PNG or JPEG by suffix; ``array`` is [H, W] or [H, W, 3] RGB uint8."""
    import cv2

    path = pathlib.Path(path)
    array = np.asarray(array)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix.lower(), array, params)
    if not ok:
        raise InputDataError(f"{path}: OpenCV could not encode the image")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def read_image(path, *, grayscale: bool = False) -> np.ndarray:
    """RGB uint8 [H, W, 3] (or [H, W] with ``grayscale``); clear error for unreadable files."""
    import cv2

    path = require_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if img is None:
        raise InputDataError(f"{path}: not a readable image")
    return img if grayscale else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_raster(path, sidecar=None) -> tuple[np.ndarray, RasterGrid]:
    """A georeferenced raster: a GeoTIFF, or an image with a JSON sidecar (``X.json`` by default)."""
    path = pathlib.Path(path)
    if path.suffix.lower() in (".tif", ".tiff"):
        return read_geotiff(path)
    sidecar = pathlib.Path(sidecar) if sidecar else path.with_suffix(".json")
    if not sidecar.exists():
        raise InputDataError(f"{path}: no georeferencing: expected a GeoTIFF or a sidecar {sidecar.name}")
    array = read_image(path)
    grid = RasterGrid.from_json(read_json(sidecar), source=str(sidecar))
    if array.shape[:2] != (grid.height, grid.width):
        raise InputDataError(f"{path}: image is {array.shape[1]}x{array.shape[0]} but {sidecar.name} says "
                             f"{grid.width}x{grid.height}")
    return array, grid
