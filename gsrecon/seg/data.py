"""Labelled orthophotos -> training tiles, split by area, with joint image + mask augmentation.

Two kinds of data:

- a **root**: a ``gsrecon synth`` folder (``ortho/ortho.tif`` + ``ortho/trees.png``) or a folder with
  ``images/NAME.{tif,png,jpg}`` and ``masks/NAME.png`` of the same size;
- a **pair**: a user's orthophoto (GeoTIFF, or an image) and its label, which is one of
  - a mask raster: a GeoTIFF on the orthophoto's grid and CRS, or an image of the same size;
  - crown or canopy polygons (GeoJSON, GeoPackage, Shapefile), rasterised onto the orthophoto's grid;
  - a classified point cloud (LAS/LAZ/PLY), turned into a canopy mask by the ``point_labeller`` the entry
    point gives (:func:`gsrecon.geom.canopy.canopy_labels`).

Masks hold {0, 1} or {0, 255}. Pixels the orthophoto marks as nodata, and pixels a label leaves
unlabelled, are left out of the loss and the metrics (``valid``). With a training GSD every image is
resampled to it (pixel areas averaged) so that one model sees one scale.

Split by area. ``columns``: in every image the right-most ``val_fraction`` of the columns is validation.
``blocks``: every image is cut into square blocks of ``block_px``; the blocks of all images are ranked by
their tree share and every ``1/val_fraction``-th is validation, so that validation sees as many trees as
training, and a small image may be validation whole. An image marked ``train_only`` (pseudo-labels) is
never validation. A
training tile lies inside training area, a validation tile inside validation area: no pixel is on both sides.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
from typing import Callable, Literal

import numpy as np
import torch

from gsrecon.core.crs import crs_label, same_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.rasters import TIFF_SUFFIXES, GeoTiffReader, read_image
from gsrecon.core.io.vectors import read_polygons

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")
VECTOR_SUFFIXES = (".geojson", ".json", ".gpkg", ".shp", ".fgb")
CLOUD_SUFFIXES = (".las", ".laz", ".ply")

# (cloud path, orthophoto grid, orthophoto CRS) -> an object with ``mask`` and ``valid`` [H, W] bool arrays
PointLabeller = Callable[[pathlib.Path, RasterGrid, object], object]


@dataclasses.dataclass
class LabelledImage:
    name: str
    image: np.ndarray               # [H, W, 3] uint8
    mask: np.ndarray                # [H, W] uint8 in {0, 1}
    valid: np.ndarray | None = None  # [H, W] bool: labelled and not nodata (None: every pixel)
    gsd_m: float | None = None
    train_only: bool = False        # never validation (pseudo-labels: a model's own answers)


@dataclasses.dataclass(frozen=True)
class Ortho:
    image: np.ndarray               # [H, W, 3] uint8
    valid: np.ndarray | None
    grid: RasterGrid | None
    crs: object


LEVELS_PERCENT = (0.5, 99.5)     # an orthophoto of more than 8 bits: its per-band levels, cut at these


def eight_bit_levels(rgb: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Per band, the values mapped to 0 and 255 when an orthophoto of another type than uint8 (16-bit,
    float) is read as 8-bit RGB: the ``LEVELS_PERCENT`` percentiles of its valid pixels ([3, 2])."""
    a = rgb.reshape(-1, rgb.shape[-1]).astype(np.float64)
    if valid is not None:
        a = a[valid.reshape(-1)]
    a = a[np.isfinite(a).all(axis=1)]
    if len(a) == 0:
        raise InputDataError("no valid pixel to take the orthophoto's levels from")
    lv = np.percentile(a, LEVELS_PERCENT, axis=0).T
    lv[:, 1] = np.maximum(lv[:, 1], lv[:, 0] + 1e-9)      # a flat band: one level
    return lv


def to_eight_bit(rgb: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """``rgb`` [..., 3] mapped linearly by ``levels`` (:func:`eight_bit_levels`) to uint8, clipped."""
    x = (rgb.astype(np.float32) - levels[:, 0].astype(np.float32)) * \
        (255.0 / (levels[:, 1] - levels[:, 0])).astype(np.float32)
    return np.clip(np.nan_to_num(x, nan=0.0) + 0.5, 0, 255).astype(np.uint8)


def levels_note(path, dtype, levels: np.ndarray) -> str:
    bands = ", ".join(f"{b} {lo:.6g}-{hi:.6g}" for b, (lo, hi) in zip("RGB", levels))
    return (f"{path}: a {dtype} orthophoto, read as 8-bit RGB by its own levels (the {LEVELS_PERCENT[0]:g}-"
            f"{LEVELS_PERCENT[1]:g} % percentiles of each band: {bands}); --set rescale=never refuses such a file")


def _rgb_bands(array: np.ndarray, path, bands: tuple[int, ...] | None) -> np.ndarray:
    """The three bands of ``array`` ([H, W] or [H, W, C]) the model reads as R, G, B: ``bands`` (1-based)
    where given, otherwise the image must have exactly three. Anything else is refused with what to do."""
    a = array[..., None] if array.ndim == 2 else array
    n = a.shape[2]
    if bands is not None:
        if len(bands) != 3 or min(bands) < 1 or max(bands) > n:
            raise InputDataError(f"{path}: --bands {','.join(map(str, bands))} does not pick 3 of its {n} bands")
        return a[..., [b - 1 for b in bands]]
    if n != 3:
        hint = {1: "a single band (greyscale)", 4: "4 bands (RGBA or RGB + near-infrared)"}.get(n, f"{n} bands")
        raise InputDataError(f"{path}: the orthophoto has {hint}; the model reads 3 (RGB): name them with "
                             f"--bands, e.g. --bands 1,2,3")
    return a


def select_bands(array: np.ndarray, path, bands: tuple[int, ...] | None = None,
                 levels: np.ndarray | None = None) -> np.ndarray:
    """The model's RGB bands of ``array`` (:func:`_rgb_bands`) as uint8: an image of another type than uint8
    is mapped by ``levels`` (:func:`eight_bit_levels`), and refused without them."""
    a = _rgb_bands(array, path, bands)
    if a.dtype != np.uint8:
        if levels is None:
            raise InputDataError(f"{path}: the model reads 8-bit RGB, the orthophoto is {a.dtype} (with "
                                 f"rescale: auto, the default, it is read by its own levels)")
        return to_eight_bit(a, levels)
    return np.ascontiguousarray(a)


def rgb_levels(array: np.ndarray, path, bands: tuple[int, ...] | None, valid: np.ndarray | None,
               rescale: str) -> np.ndarray | None:
    """The levels that read ``array`` (the orthophoto, or a decimated read of it) as 8-bit RGB: None for a
    uint8 one or with ``rescale: never``; else :func:`eight_bit_levels` of its RGB bands, with a warning."""
    if array.dtype == np.uint8 or rescale == "never":
        return None
    try:
        levels = eight_bit_levels(_rgb_bands(array, path, bands), valid)
    except InputDataError as e:
        msg = str(e)
        raise InputDataError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    log.warning(levels_note(path, array.dtype, levels))
    return levels


def _georeferenced(path) -> GeoTiffReader | None:
    """``path`` opened as a GeoTIFF, or None for a TIFF without georeferencing (other errors raise)."""
    try:
        return GeoTiffReader(path)
    except InputDataError as e:
        if "no georeferencing" not in str(e):
            raise
    return None


def read_ortho(path, bands: tuple[int, ...] | None = None, rescale: str = "auto") -> Ortho:
    """An orthophoto whole: a GeoTIFF with its grid, CRS and valid pixels; an image (or a TIFF without
    georeferencing) with neither. One of more than 8 bits is read by its own levels (:func:`rgb_levels`)."""
    path = pathlib.Path(path)
    if path.suffix.lower() in TIFF_SUFFIXES:
        reader = _georeferenced(path)
        if reader is not None:
            with reader:
                a, valid = reader.read()
                return Ortho(select_bands(a, path, bands, rgb_levels(a, path, bands, valid, rescale)),
                             None if valid.all() else valid, reader.info.grid, reader.info.crs)
        import rasterio

        with rasterio.open(str(path)) as ds:
            a = np.moveaxis(ds.read(), 0, -1)
    else:
        a = read_image(path)
    return Ortho(select_bands(a, path, bands, rgb_levels(a, path, bands, None, rescale)), None, None, None)


def _binary(m: np.ndarray, path) -> np.ndarray:
    values = set(np.unique(m).tolist())
    if values <= {0, 1}:
        return m.astype(np.uint8)
    if values <= {0, 255}:
        return (m // 255).astype(np.uint8)
    raise InputDataError(f"{path}: mask values must be {{0, 1}} or {{0, 255}}, found {sorted(values)[:6]}")


def load_mask(path) -> np.ndarray:
    return _binary(read_image(path, grayscale=True), path)


def _mask_label(path: pathlib.Path, ortho: Ortho, image_path: pathlib.Path) -> tuple[np.ndarray, np.ndarray | None]:
    reader = _georeferenced(path) if path.suffix.lower() in TIFF_SUFFIXES else None
    if reader is not None:
        with reader:
            info = reader.info
            if ortho.grid is not None:
                if info.grid != ortho.grid:
                    raise InputDataError(f"{path}: the label's grid ({info.grid.width}x{info.grid.height} px of "
                                         f"{info.grid.gsd_m:g} m at {info.grid.x0:.2f}, {info.grid.y0:.2f}) is not "
                                         f"{image_path.name}'s ({ortho.grid.width}x{ortho.grid.height} px of "
                                         f"{ortho.grid.gsd_m:g} m at {ortho.grid.x0:.2f}, {ortho.grid.y0:.2f}); "
                                         f"resample it onto the orthophoto's grid")
                if info.crs is not None and ortho.crs is not None and not same_crs(info.crs, ortho.crs):
                    raise InputDataError(f"{path}: the label is in {crs_label(info.crs)}, {image_path.name} in "
                                         f"{crs_label(ortho.crs)}")
            a, valid = reader.read()
            if a.ndim != 2:
                raise InputDataError(f"{path}: a mask has one band, this raster {a.shape[2]}")
            return _binary(np.where(valid, a, 0), path), (None if valid.all() else valid)
    m = load_mask(path)
    if m.shape != ortho.image.shape[:2]:
        raise InputDataError(f"{path}: mask is {m.shape[1]}x{m.shape[0]} but {image_path.name} is "
                             f"{ortho.image.shape[1]}x{ortho.image.shape[0]}")
    return m, None


def rasterise_polygons(polygons: list, grid: RasterGrid) -> np.ndarray:
    """[H, W] uint8: 1 where a pixel's centre lies in one of ``polygons`` (shapely, grid coordinates)."""
    from rasterio.features import rasterize
    from rasterio.transform import Affine

    if not polygons:
        return np.zeros((grid.height, grid.width), np.uint8)
    return rasterize([(p, 1) for p in polygons], out_shape=(grid.height, grid.width), fill=0, dtype="uint8",
                     transform=Affine(grid.gsd_m, 0, grid.x0, 0, -grid.gsd_m, grid.y0))


def _polygon_label(path: pathlib.Path, ortho: Ortho, image_path: pathlib.Path) -> np.ndarray:
    if ortho.grid is None:
        raise InputDataError(f"{image_path}: polygons need a georeferenced orthophoto (a GeoTIFF) to be rasterised on")
    polygons, crs = read_polygons(path)
    if not polygons:
        raise InputDataError(f"{path}: no polygons")
    if crs is not None and ortho.crs is not None and not same_crs(crs, ortho.crs):
        raise InputDataError(f"{path}: the polygons are in {crs_label(crs)}, {image_path.name} in "
                             f"{crs_label(ortho.crs)}; reproject them (e.g. ogr2ogr -t_srs)")
    return rasterise_polygons(polygons, ortho.grid)


def load_pair(image_path, label_path, *, bands: tuple[int, ...] | None = None,
              point_labeller: PointLabeller | None = None, train_only: bool = False) -> LabelledImage:
    """An orthophoto and its label (a mask raster, polygons or a classified point cloud, by suffix)."""
    image_path, label_path = pathlib.Path(image_path), pathlib.Path(label_path)
    for p in (image_path, label_path):
        if not p.exists():
            raise InputDataError(f"{p}: file not found")
    ortho = read_ortho(image_path, bands)
    kind = label_path.suffix.lower()
    valid = ortho.valid
    if kind in IMAGE_SUFFIXES:
        mask, label_valid = _mask_label(label_path, ortho, image_path)
    elif kind in VECTOR_SUFFIXES:
        mask, label_valid = _polygon_label(label_path, ortho, image_path), None
    elif kind in CLOUD_SUFFIXES:
        if ortho.grid is None:
            raise InputDataError(f"{image_path}: labels from a point cloud need a georeferenced orthophoto")
        if point_labeller is None:
            raise InputDataError(f"{label_path}: labels from point clouds are made by gsrecon's entry points "
                                 f"(gsrecon train-treeseg, train/treeseg.py)")
        canopy = point_labeller(label_path, ortho.grid, ortho.crs)
        mask, label_valid = canopy.mask.astype(np.uint8), canopy.valid
    else:
        raise InputDataError(f"{label_path}: unknown label kind {kind!r}: a mask ({', '.join(IMAGE_SUFFIXES)}), "
                             f"polygons ({', '.join(VECTOR_SUFFIXES)}) or a point cloud ({', '.join(CLOUD_SUFFIXES)})")
    if label_valid is not None:
        valid = label_valid if valid is None else valid & label_valid
    if valid is not None and not valid.any():
        raise InputDataError(f"{label_path}: no pixel of {image_path.name} is labelled")
    name = image_path.stem if image_path.stem != "ortho" else image_path.parent.parent.name
    return LabelledImage(name, ortho.image, mask, valid, ortho.grid.gsd_m if ortho.grid else None,
                         train_only=train_only)


def discover(root) -> list[LabelledImage]:
    root = pathlib.Path(root)
    if (root / "ortho" / "ortho.tif").is_file() and (root / "ortho" / "trees.png").is_file():
        return [load_pair(root / "ortho" / "ortho.tif", root / "ortho" / "trees.png")]
    if (root / "images").is_dir() and (root / "masks").is_dir():
        images = sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise InputDataError(f"{root / 'images'}: no images")
        out = []
        for p in images:
            masks = [m for m in (root / "masks").glob(p.stem + ".*") if m.suffix.lower() in IMAGE_SUFFIXES]
            if not masks:
                raise InputDataError(f"{p}: no mask {root / 'masks' / (p.stem + '.png')}")
            out.append(load_pair(p, masks[0]))
        return out
    raise InputDataError(f"{root}: expected a synth folder (ortho/ortho.tif, ortho/trees.png) or images/ and masks/")


def resample_to(im: LabelledImage, gsd_m: float) -> LabelledImage:
    """``im`` at ``gsd_m``: pixel areas averaged (a mask pixel is tree where most of its area is, and
    labelled where all of it is); unchanged where it has no GSD or already has this one."""
    import cv2

    if im.gsd_m is None or abs(im.gsd_m - gsd_m) <= 1e-6 * gsd_m:
        return im
    H, W = im.mask.shape
    size = (max(1, int(round(W * im.gsd_m / gsd_m))), max(1, int(round(H * im.gsd_m / gsd_m))))
    interp = cv2.INTER_AREA if gsd_m > im.gsd_m else cv2.INTER_LINEAR
    image = cv2.resize(im.image, size, interpolation=interp)
    mask = (cv2.resize(im.mask.astype(np.float32), size, interpolation=interp) >= 0.5).astype(np.uint8)
    valid = None
    if im.valid is not None:
        valid = cv2.resize(im.valid.astype(np.float32), size, interpolation=interp) >= 1.0 - 1e-6
    return dataclasses.replace(im, image=image, mask=mask, valid=valid, gsd_m=gsd_m)


def tile_origins(width: int, height: int, tile: int, stride: int, x_lo: int, x_hi: int,
                 y_lo: int = 0, y_hi: int | None = None) -> list[tuple[int, int]]:
    """Top-left corners of tiles lying inside columns [x_lo, x_hi) and rows [y_lo, y_hi)."""
    y_hi = height if y_hi is None else y_hi
    if x_hi - x_lo < tile or y_hi - y_lo < tile:
        return []
    xs = list(range(x_lo, x_hi - tile + 1, stride))
    if xs[-1] != x_hi - tile:
        xs.append(x_hi - tile)
    ys = list(range(y_lo, y_hi - tile + 1, stride))
    if ys[-1] != y_hi - tile:
        ys.append(y_hi - tile)
    return [(x, y) for y in ys for x in xs]


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    import cv2

    u8 = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(u8[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0


def photometric_real(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What real orthophotos do that synthetic ones do not: illumination and white balance (gamma, per-band
    gain), haze, blur, sensor noise and JPEG artefacts. ``img`` [h, w, 3] float in [0, 1]."""
    import cv2

    img = np.clip(img, 0, 1) ** rng.uniform(0.7, 1.4)
    img = img * rng.uniform(0.8, 1.2, 3)[None, None]
    if rng.random() < 0.3:                                   # haze: a veil towards a light grey
        img = img * (1 - (a := rng.uniform(0.0, 0.25))) + a * rng.uniform(0.6, 0.9)
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(np.ascontiguousarray(img, dtype=np.float32), (0, 0), rng.uniform(0.3, 1.2))
    if rng.random() < 0.3:
        img = img + rng.normal(0, rng.uniform(0.005, 0.03), img.shape)
    img = np.clip(img, 0, 1).astype(np.float32)
    if rng.random() < 0.5:
        img = _jpeg(img, int(rng.integers(35, 90)))
    return img


class TileDataset(torch.utils.data.Dataset):
    """Tiles of labelled images; ``augment`` applies flips, 90-degree turns, colour jitter and scale
    (``scale_range``: the GSD jitter); ``photometric="real"`` adds :func:`photometric_real`.

    Items: ``(image [3, t, t], target [2, t, t])``; target channel 0 the label, 1 the weight (0 = nodata)."""

    def __init__(self, images: list[LabelledImage], tiles: list[tuple[int, int, int]], tile: int, augment: bool,
                 seed: int = 0, *, photometric: Literal["basic", "real"] = "basic",
                 scale_range: tuple[float, float] = (0.8, 1.25)):
        self.images, self.tiles, self.tile, self.augment, self.seed = images, tiles, tile, augment, seed
        self.photometric, self.scale_range = photometric, scale_range
        self.epoch = 0

    def __len__(self):
        return len(self.tiles)

    def __getitem__(self, i):
        import cv2

        k, x, y = self.tiles[i]
        im, t = self.images[k], self.tile
        valid = im.valid if im.valid is not None else None
        rng = np.random.default_rng([self.seed, self.epoch, i])
        if self.augment and rng.random() < 0.5:  # scale: crop a larger/smaller window and resize to the tile
            s = rng.uniform(*self.scale_range)
            w = int(round(t * s))
            H, W = im.mask.shape
            w = min(w, H, W)
            x0 = int(np.clip(x + (t - w) // 2, 0, W - w))
            y0 = int(np.clip(y + (t - w) // 2, 0, H - w))
            img = cv2.resize(im.image[y0:y0 + w, x0:x0 + w], (t, t), interpolation=cv2.INTER_LINEAR)
            msk = cv2.resize(im.mask[y0:y0 + w, x0:x0 + w], (t, t), interpolation=cv2.INTER_NEAREST)
            wgt = (cv2.resize(valid[y0:y0 + w, x0:x0 + w].astype(np.uint8), (t, t), interpolation=cv2.INTER_NEAREST)
                   if valid is not None else None)
        else:
            img = im.image[y:y + t, x:x + t]
            msk = im.mask[y:y + t, x:x + t]
            wgt = valid[y:y + t, x:x + t] if valid is not None else None
        img = img.astype(np.float32) / 255.0
        target = np.stack([msk.astype(np.float32),
                           np.ones((t, t), np.float32) if wgt is None else wgt.astype(np.float32)], axis=-1)
        if self.augment:
            if rng.random() < 0.5:
                img, target = img[:, ::-1], target[:, ::-1]
            if rng.random() < 0.5:
                img, target = img[::-1], target[::-1]
            k90 = int(rng.integers(4))
            img, target = np.rot90(img, k90), np.rot90(target, k90)
            # colour jitter: brightness, contrast, saturation
            img = img * rng.uniform(0.85, 1.15)
            mean = img.mean()
            img = (img - mean) * rng.uniform(0.85, 1.15) + mean
            grey = img.mean(axis=2, keepdims=True)
            img = (img - grey) * rng.uniform(0.85, 1.15) + grey
            img = np.clip(img, 0, 1)
            if self.photometric == "real":
                img = photometric_real(img, rng)
        x_t = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32))
        y_t = torch.from_numpy(np.ascontiguousarray(target.transpose(2, 0, 1)))
        return x_t, y_t


def _blocks(im: LabelledImage, tile: int, b: int) -> list[tuple[int, int, int, int, float]]:
    """``(x0, x1, y0, y1, tree share)`` of the square blocks of ``im``; the last block of a row or column
    runs to the image's edge."""
    H, W = im.mask.shape
    labelled = im.valid if im.valid is not None else np.ones((H, W), bool)
    out = []
    for y in range(0, H - tile + 1, b):
        for x in range(0, W - tile + 1, b):
            x1 = W if x + b + tile > W else x + b
            y1 = H if y + b + tile > H else y + b
            n = labelled[y:y1, x:x1].sum()
            out.append((x, x1, y, y1, float((im.mask[y:y1, x:x1] * labelled[y:y1, x:x1]).sum() / max(1, n))))
    return out


def split_tiles(images: list[LabelledImage], tile: int, stride: int, val_fraction: float,
                split: Literal["columns", "blocks"] = "columns", block_px: int | None = None,
                min_labelled: float = 0.1):
    """``(train, val)`` lists of ``(image index, x, y)`` tiles, split by area (module docstring: blocks are
    ranked over all images); tiles with less than ``min_labelled`` of their pixels labelled are left out."""
    train, val = [], []

    def add(k, im, origins, to):
        to += [(k, x, y) for x, y in origins
               if im.valid is None or im.valid[y:y + tile, x:x + tile].mean() >= min_labelled]

    for k, im in enumerate(images):
        H, W = im.mask.shape
        if im.train_only:
            add(k, im, tile_origins(W, H, tile, stride, 0, W), train)
        elif split == "columns":
            cut = int(round(W * (1 - val_fraction)))
            add(k, im, tile_origins(W, H, tile, stride, 0, cut), train)
            add(k, im, tile_origins(W, H, tile, stride, cut, W), val)
    if split == "columns":
        return train, val
    b = block_px or 2 * tile
    blocks = [(k, *blk) for k, im in enumerate(images) if not im.train_only for blk in _blocks(im, tile, b)]
    every = max(2, int(round(1 / max(val_fraction, 1e-6))))
    order = sorted(range(len(blocks)), key=lambda i: -blocks[i][5])     # stable: ties keep image order
    is_val = set(order[every // 2::every])
    for i, (k, x0, x1, y0, y1, _) in enumerate(blocks):
        H, W = images[k].mask.shape
        add(k, images[k], tile_origins(W, H, tile, stride, x0, x1, y0, y1), val if i in is_val else train)
    return train, val
