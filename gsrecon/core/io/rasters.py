"""Rasters on disk: GeoTIFF through rasterio (GDAL), PNG/JPEG images (OpenCV) with a JSON sidecar.

Reading takes any GeoTIFF GDAL reads: JPEG, LZW, Deflate, ZSTD or WebP compression, tiled or striped,
BigTIFF, COG with overviews, nodata values, internal masks and alpha bands, PixelIsPoint (GDAL moves the
transform to pixel corners) and the CRS. Large orthophotos are read in row strips
(:class:`GeoTiffReader`), never whole.

Writing gives a Cloud-Optimised GeoTIFF: tiled, Deflate with a predictor, overviews, BigTIFF where the
size needs it, and the CRS and nodata of the raster. A north-up transform with square pixels is the
:class:`~gsrecon.core.frames.RasterGrid` convention; anything else is refused with the reason.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import warnings

import numpy as np

from gsrecon.core.crs import crs_label, crs_text, parse_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.atomic import atomic_path, read_json, require_file, write_json
from gsrecon.core.runtime import num_threads

log = logging.getLogger(__name__)
TIFF_SUFFIXES = (".tif", ".tiff")
COG_BLOCK = 512


@dataclasses.dataclass
class Raster:
    """Pixels on a grid: ``array`` [H, W] or [H, W, C]; ``valid`` [H, W] bool (None: every pixel)."""

    array: np.ndarray
    grid: RasterGrid
    crs: object = None  # pyproj CRS, or None where the file has none
    nodata: float | None = None
    valid: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class RasterInfo:
    path: str
    grid: RasterGrid
    crs: object
    nodata: float | None
    count: int
    dtype: str
    compression: str | None


def _crs_of(ds, path):
    if ds.crs is None:
        return None
    return parse_crs(ds.crs.to_wkt(), str(path))


def _grid_of(ds, path) -> RasterGrid:
    t = ds.transform
    if t.is_identity and not ds.gcps[0]:
        raise InputDataError(f"{path}: the TIFF has no georeferencing (no geotransform); a GeoTIFF is needed")
    if abs(t.b) > 1e-12 or abs(t.d) > 1e-12:
        raise InputDataError(f"{path}: the raster is rotated (transform {tuple(t)[:6]}); gsrecon needs a north-up "
                             f"raster: warp it with `gdalwarp` first")
    if t.a <= 0 or t.e >= 0:
        raise InputDataError(f"{path}: the raster is not north-up (pixel size {t.a}, {t.e}); warp it first")
    if abs(t.a + t.e) > 1e-6 * t.a:
        raise InputDataError(f"{path}: pixels are not square ({t.a} x {-t.e}); resample with "
                             f"`gdalwarp -tr {t.a} {t.a}`")
    return RasterGrid(x0=t.c, y0=t.f, gsd_m=float(t.a), width=ds.width, height=ds.height)


def _open(path):
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    path = require_file(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            return rasterio.open(str(path))
    except RasterioIOError as e:
        raise InputDataError(f"{path}: not a readable raster ({e})") from None


def _pixels_and_valid(a: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bands-first pixels as [h, w] or [h, w, C], and the mask with NaN pixels of a float raster invalid."""
    if a.dtype.kind == "f":
        valid &= np.isfinite(a).all(axis=0)
    return (a[0] if len(a) == 1 else np.moveaxis(a, 0, -1)), valid


class GeoTiffReader:
    """An open GeoTIFF: its :class:`RasterInfo`, and rows read on demand (``with GeoTiffReader(p) as r``)."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.ds = _open(path)
        try:
            self.info = RasterInfo(str(path), _grid_of(self.ds, path), _crs_of(self.ds, path), self.ds.nodata,
                                   self.ds.count, self.ds.dtypes[0],
                                   self.ds.compression.name if self.ds.compression else None)
        except Exception:
            self.ds.close()
            raise
        if self.info.crs is None:
            log.warning("%s: the GeoTIFF has no CRS; outputs from it will have none (give --crs to assign one)",
                        path)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.ds.close()

    @property
    def shape(self) -> tuple[int, int]:
        return self.info.grid.height, self.info.grid.width

    def _window(self, row0: int, row1: int | None):
        from rasterio.windows import Window

        row1 = self.ds.height if row1 is None else row1
        return Window(0, row0, self.ds.width, row1 - row0)

    def _decode(self, what: str, fn, win):
        from rasterio.errors import RasterioIOError

        try:
            return fn(window=win)
        except RasterioIOError as e:
            raise InputDataError(f"{self.path}: {what} of rows {win.row_off}..{win.row_off + win.height} cannot be "
                                 f"decoded ({e})") from None

    def read(self, row0: int = 0, row1: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rows ``[row0, row1)``: (pixels [h, W] or [h, W, C], valid [h, W] bool)."""
        win = self._window(row0, row1)
        a = self._decode("pixels", self.ds.read, win)
        return _pixels_and_valid(a, self._decode("the mask", self.ds.dataset_mask, win) > 0)

    def decimated(self, max_px: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        """The whole raster read at most ``max_px`` pixels on its longer side (nearest pixels; GDAL takes
        them from an overview where the file has one): (pixels [h, w] or [h, w, C], valid [h, w] bool)."""
        from rasterio.enums import Resampling
        from rasterio.errors import RasterioIOError

        f = max(1, -(-max(self.ds.width, self.ds.height) // max_px))
        shape = (max(1, self.ds.height // f), max(1, self.ds.width // f))
        try:
            a = self.ds.read(out_shape=(self.ds.count, *shape), resampling=Resampling.nearest)
            valid = self.ds.dataset_mask(out_shape=shape, resampling=Resampling.nearest) > 0
        except RasterioIOError as e:
            raise InputDataError(f"{self.path}: pixels cannot be decoded ({e})") from None
        return _pixels_and_valid(a, valid)

    def valid(self, row0: int = 0, row1: int | None = None) -> np.ndarray:
        """Which pixels of rows ``[row0, row1)`` hold data (nodata, masks, alpha and NaN aside)."""
        if self.ds.nodata is None and self.ds.dtypes[0][0] != "f" and not self._has_mask():
            return np.ones((self._window(row0, row1).height, self.ds.width), dtype=bool)
        return self.read(row0, row1)[1]

    def _has_mask(self) -> bool:
        from rasterio.enums import MaskFlags

        return any(MaskFlags.all_valid not in flags for flags in self.ds.mask_flag_enums)


def geotiff_info(path) -> RasterInfo:
    """Grid, CRS, nodata, bands and compression of a GeoTIFF, without reading its pixels."""
    with GeoTiffReader(path) as r:
        return r.info


def read_geotiff(path) -> Raster:
    with GeoTiffReader(path) as r:
        array, valid = r.read()
        return Raster(array, r.info.grid, r.info.crs, r.info.nodata, None if valid.all() else valid)


def warp(raster: Raster, dst_crs) -> Raster:
    """``raster`` reprojected to ``dst_crs`` on a north-up grid of the same pixel size (classes by nearest
    neighbour, images and heights bilinear); pixels it does not cover are invalid."""
    import rasterio
    from rasterio.transform import Affine
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    src_crs = rasterio.crs.CRS.from_wkt(raster.crs.to_wkt())
    dst = rasterio.crs.CRS.from_wkt(dst_crs.to_wkt())
    g = raster.grid
    transform, width, height = calculate_default_transform(src_crs, dst, g.width, g.height, *g.bounds,
                                                           resolution=g.gsd_m)
    bands = raster.array[None] if raster.array.ndim == 2 else np.moveaxis(raster.array, -1, 0)
    out = np.zeros((len(bands), height, width), dtype=bands.dtype)
    src_valid = np.ones(bands.shape[1:], np.uint8) if raster.valid is None else raster.valid.astype(np.uint8)
    valid = np.zeros((height, width), np.uint8)
    src_t = Affine(g.gsd_m, 0, g.x0, 0, -g.gsd_m, g.y0)
    method = Resampling.nearest if _resampling(bands.dtype, len(bands)) == "NEAREST" else Resampling.bilinear
    reproject(bands, out, src_transform=src_t, src_crs=src_crs, dst_transform=transform, dst_crs=dst,
              resampling=method)
    reproject(src_valid, valid, src_transform=src_t, src_crs=src_crs, dst_transform=transform, dst_crs=dst,
              resampling=Resampling.nearest)
    grid = RasterGrid(x0=transform.c, y0=transform.f, gsd_m=g.gsd_m, width=width, height=height)
    return Raster(out[0] if len(out) == 1 else np.moveaxis(out, 0, -1), grid, dst_crs, raster.nodata, valid > 0)


def _resampling(dtype, bands: int) -> str:
    """Overviews: class masks keep their classes, images and heights average."""
    return "NEAREST" if np.dtype(dtype).kind in "iub" and bands == 1 else "AVERAGE"


def write_geotiff(path, array, grid: RasterGrid, *, crs, nodata: float | None = None,
                  shape: tuple | None = None, dtype=None, tile: int | None = None) -> None:
    """Write ``array`` ([H, W] or [H, W, C]) on ``grid`` in ``crs`` (a pyproj CRS, None: none known) as a COG.

    ``array`` may also be an iterator of ``tile`` x ``tile`` tiles in row-major order (give ``shape``
    and ``dtype``): the raster is then written without ever being held whole.
    """
    import rasterio
    from rasterio.shutil import copy as rio_copy
    from rasterio.transform import Affine
    from rasterio.windows import Window

    streaming = not isinstance(array, np.ndarray) and shape is not None
    if not streaming:
        array = np.asarray(array)
        shape, dtype = array.shape, array.dtype
    if tuple(shape[:2]) != (grid.height, grid.width):
        raise InputDataError(f"{path}: array {tuple(shape[:2])} does not match grid {grid.height}x{grid.width}")
    dtype = np.dtype(dtype)
    crs = parse_crs(crs, f"{path}: crs")
    if dtype == np.bool_:
        array, dtype = (array.astype(np.uint8) if not streaming else array), np.dtype(np.uint8)
    bands = shape[2] if len(shape) == 3 else 1
    block = tile or COG_BLOCK
    profile = dict(driver="GTiff", width=grid.width, height=grid.height, count=bands, dtype=dtype.name,
                   transform=Affine(grid.gsd_m, 0.0, grid.x0, 0.0, -grid.gsd_m, grid.y0),
                   crs=rasterio.crs.CRS.from_wkt(crs.to_wkt()) if crs is not None else None, nodata=nodata,
                   tiled=True, blockxsize=block, blockysize=block, compress="DEFLATE", bigtiff="IF_SAFER")
    if bands in (3, 4) and dtype == np.uint8:
        profile["photometric"] = "RGB"
    path = pathlib.Path(path)
    with atomic_path(path) as tmp:
        stage = tmp.with_name(tmp.stem + ".stage.tif")
        try:
            with rasterio.open(str(stage), "w", **profile) as ds:
                if streaming:
                    tiles_x = -(-grid.width // block)
                    for i, t in enumerate(array):
                        r0, c0 = (i // tiles_x) * block, (i % tiles_x) * block
                        h, w = min(block, grid.height - r0), min(block, grid.width - c0)
                        t = np.asarray(t)[:h, :w]
                        ds.write(t[None] if t.ndim == 2 else np.moveaxis(t, -1, 0), window=Window(c0, r0, w, h))
                else:
                    ds.write(array[None] if array.ndim == 2 else np.moveaxis(array, -1, 0))
            rio_copy(str(stage), str(tmp), driver="COG", COMPRESS="DEFLATE", PREDICTOR="YES",
                     BLOCKSIZE=str(block), BIGTIFF="IF_SAFER", NUM_THREADS=str(num_threads()),
                     OVERVIEW_RESAMPLING=_resampling(dtype, bands))
        finally:
            stage.unlink(missing_ok=True)


# ---- plain images, and images with a JSON grid sidecar ---------------------------------------------

def write_image(path, array: np.ndarray, *, jpeg_quality: int = 92) -> None:
    """PNG or JPEG by suffix; ``array`` is [H, W], [H, W, 3] RGB or (PNG) [H, W, 4] RGBA, uint8."""
    import cv2

    path = pathlib.Path(path)
    array = np.asarray(array)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGBA2BGRA if array.shape[2] == 4 else cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix.lower(), array, params)
    if not ok:
        raise InputDataError(f"{path}: OpenCV could not encode the image")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def sample_nearest(raster: Raster, x, y) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of ``raster`` under the world points (``x``, ``y``, arrays of one shape), nearest: (values of
    the points inside it, [N, ...] in the order of ``inside``), and ``inside`` (bool, the points' shape; a
    point on an invalid pixel is not inside)."""
    col, row, inside = raster.grid.world_to_index(x, y)
    if raster.valid is not None:
        inside[inside] = raster.valid[row[inside], col[inside]]
    return raster.array[row[inside], col[inside]], inside


def to_rgb8(array: np.ndarray) -> np.ndarray:
    """An image's first three bands as [H, W, 3] uint8 for display: 8-bit as it is, a grey band repeated,
    other types stretched between their 2nd and 98th percentiles."""
    a = array if array.ndim == 3 else array[..., None]
    a = a[..., :3] if a.shape[2] >= 3 else a[..., :1].repeat(3, axis=2)
    if a.dtype == np.uint8:
        return a
    f = a.astype(np.float32)
    lo, hi = np.nanpercentile(f, 2), np.nanpercentile(f, 98)
    return (np.clip((f - lo) / max(hi - lo, 1e-9), 0, 1) * 255).astype(np.uint8)


def read_image(path, *, grayscale: bool = False) -> np.ndarray:
    """The pixels of an image file, georeferenced or not: RGB uint8 [H, W, 3] (or [H, W] with
    ``grayscale``; a one-band TIFF stays [H, W]); clear error for unreadable files."""
    import cv2

    path = require_file(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        with _open(path) as ds:
            a = ds.read()
        a = a[0] if len(a) == 1 else np.moveaxis(a[:3], 0, -1)
        if grayscale and a.ndim == 3:
            return cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY)
        return a
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if img is None:
        raise InputDataError(f"{path}: not a readable image")
    return img if grayscale else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_grid_sidecar(path, grid: RasterGrid, crs) -> None:
    """The JSON sidecar that georeferences a PNG/JPEG: its grid and CRS."""
    write_json(path, {**grid.to_json(), "crs": crs_text(crs)})


def read_raster(path, sidecar=None) -> Raster:
    """A georeferenced raster: a GeoTIFF, or an image with a JSON sidecar (``X.json`` by default)."""
    path = pathlib.Path(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        return read_geotiff(path)
    sidecar = pathlib.Path(sidecar) if sidecar else path.with_suffix(".json")
    if not sidecar.exists():
        raise InputDataError(f"{path}: no georeferencing: expected a GeoTIFF or a sidecar {sidecar.name}")
    array = read_image(path)
    meta = read_json(sidecar)
    grid = RasterGrid.from_json(meta, source=str(sidecar))
    if array.shape[:2] != (grid.height, grid.width):
        raise InputDataError(f"{path}: image is {array.shape[1]}x{array.shape[0]} but {sidecar.name} says "
                             f"{grid.width}x{grid.height}")
    return Raster(array, grid, parse_crs(meta.get("crs"), str(sidecar)))


def describe(info: RasterInfo) -> str:
    return (f"{info.grid.width}x{info.grid.height} px, {info.count} band(s) {info.dtype}, "
            f"{info.grid.gsd_m:g} m, {crs_label(info.crs)}, {info.compression or 'uncompressed'}")
