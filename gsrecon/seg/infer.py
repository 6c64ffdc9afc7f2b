"""``gsrecon segment``: sliding-window tree segmentation of an orthophoto of any size.

Tiles of ``tile_px`` overlap by ``overlap_px``; each tile's probabilities are weighted by a
ramp that falls towards the tile edges (edges see less context) and blended. Work proceeds
in strips of tile rows; a GeoTIFF (any GDAL reads: JPEG, LZW, Deflate... compressed, tiled or striped)
is read strip by strip and the mask written tile by tile, so memory is bounded by tile size x image
width, whatever the height. The mask carries the orthophoto's grid and CRS; pixels the orthophoto marks
as nodata (or masked) are "no tree" in the mask and NaN in a probability map. Runs an ONNX model with
ONNX Runtime (CPU by default) or a PyTorch checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
from typing import Literal

import numpy as np

from gsrecon.core.crs import crs_label, crs_text, same_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.rasters import (TIFF_SUFFIXES, GeoTiffReader, read_image, read_raster, write_geotiff,
                                     write_grid_sidecar, write_image)
from gsrecon.core.runtime import num_threads
from gsrecon.seg.export import load_checkpoint

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    tile_px: int = 256      # measured fastest on 2 CPU threads (cache); Dice unchanged vs 512
    overlap_px: int = 32
    batch_size: int = 8
    threshold: float = 0.5
    output: Literal["mask", "probability"] = "mask"


class _Runner:
    def __init__(self, model_path):
        model_path = pathlib.Path(model_path)
        if not model_path.is_file():
            raise InputDataError(f"{model_path}: model not found")
        if model_path.suffix.lower() == ".onnx":
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = num_threads()
            opts.inter_op_num_threads = 1
            self.sess = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
            self.multiple = 16
            self.kind = "onnx"
        else:
            import torch

            torch.set_num_threads(num_threads())
            self.model = load_checkpoint(model_path)
            self.multiple = 2 ** self.model.cfg.depth
            self.kind = "torch"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """[B, 3, H, W] float32 -> probabilities [B, H, W]."""
        if self.kind == "onnx":
            logits = self.sess.run(None, {"image": x})[0]
        else:
            import torch

            with torch.no_grad():
                logits = self.model(torch.from_numpy(x)).numpy()
        return 1.0 / (1.0 + np.exp(-logits[:, 0]))


def _ramp(n: int, overlap: int) -> np.ndarray:
    w = np.ones(n, dtype=np.float32)
    if overlap > 0:
        r = (np.arange(overlap, dtype=np.float32) + 0.5) / overlap
        w[:overlap] = r
        w[-overlap:] = r[::-1]
    return w


class ArraySource:
    """Rows of an in-memory RGB image (every pixel valid)."""

    def __init__(self, image: np.ndarray):
        self.image = image
        self.shape = image.shape[:2]

    def rows(self, y0: int, y1: int) -> np.ndarray:
        return np.asarray(self.image[y0:y1, :, :3])

    def valid(self, y0: int, y1: int) -> np.ndarray | None:
        return None


class GeoTiffSource:
    """Rows of a GeoTIFF read on demand (:class:`~gsrecon.core.io.rasters.GeoTiffReader`): the orthophoto is
    never held whole."""

    def __init__(self, path):
        self.reader = GeoTiffReader(path)
        self.shape = self.reader.shape
        self.info = self.reader.info

    def rows(self, y0: int, y1: int) -> np.ndarray:
        a, _ = self.reader.read(y0, y1)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        if a.dtype != np.uint8:
            raise InputDataError(f"{self.reader.path}: the model reads 8-bit RGB, the orthophoto is {a.dtype}")
        return a[..., :3]

    def valid(self, y0: int, y1: int) -> np.ndarray | None:
        return self.reader.valid(y0, y1)

    def close(self):
        self.reader.close()


def predict_rows(source, runner: _Runner, cfg: SegmentConfig):
    """Yield ``(y0, probabilities [rows, W] float32)`` blocks, top to bottom.

    Working memory: one strip of ``tile_px`` input rows and the blending buffers of
    ``tile_px + step`` rows, whatever the image height. Borders are padded by reflection.
    """
    H, W = source.shape
    t = cfg.tile_px
    if t % runner.multiple:
        raise InputDataError(f"tile_px must be a multiple of {runner.multiple}")
    step = t - cfg.overlap_px
    if step <= 0:
        raise InputDataError("overlap_px must be smaller than tile_px")
    ph = int(np.ceil((H - t) / step)) * step + t if H > t else t
    pw = int(np.ceil((W - t) / step)) * step + t if W > t else t
    weight = np.outer(_ramp(t, cfg.overlap_px), _ramp(t, cfg.overlap_px))
    rows = list(range(0, ph - t + 1, step))
    cols = list(range(0, pw - t + 1, step))
    acc = np.zeros((t + step, pw), dtype=np.float32)
    wacc = np.zeros((t + step, pw), dtype=np.float32)
    mode = "reflect" if min(H, W) > 1 else "edge"
    for ri, y in enumerate(rows):
        # rows [y, y + t) of the padded image: real rows, then the reflection of the last ones
        idx = np.arange(y, y + t)
        if H > 1:
            period = 2 * (H - 1)
            idx = np.abs((idx + period) % period)
            idx = np.where(idx >= H, period - idx, idx)
        else:
            idx = np.zeros_like(idx)
        lo, hi = int(idx.min()), int(idx.max()) + 1
        strip = source.rows(lo, hi)[idx - lo]
        strip = np.pad(strip, ((0, 0), (0, pw - W), (0, 0)), mode=mode)
        tiles = [strip[:, x:x + t] for x in cols]
        probs = []
        for b in range(0, len(tiles), cfg.batch_size):
            batch = np.stack(tiles[b:b + cfg.batch_size]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
            probs.append(runner(np.ascontiguousarray(batch)))
        probs = np.concatenate(probs)
        for p, x in zip(probs, cols):
            acc[:t, x:x + t] += p * weight
            wacc[:t, x:x + t] += weight
        done = step if ri < len(rows) - 1 else t       # rows no later tile touches
        y_end = min(H, y + done)
        if y < H:
            yield y, acc[:y_end - y, :W] / np.maximum(wacc[:y_end - y, :W], 1e-6)
        acc = np.roll(acc, -done, axis=0)
        wacc = np.roll(wacc, -done, axis=0)
        acc[-done:] = 0
        wacc[-done:] = 0


def predict(image: np.ndarray, runner: _Runner, cfg: SegmentConfig) -> np.ndarray:
    """Tree probability [H, W] float32 for an RGB uint8 image [H, W, 3] held in memory."""
    out = np.empty(image.shape[:2], dtype=np.float32)
    for y, block in predict_rows(ArraySource(image), runner, cfg):
        out[y:y + len(block)] = block
    return out


OUT_TILE = 256  # GeoTIFF output tiles (px)


def _tiles(strips, width: int):
    """Row-major OUT_TILE x OUT_TILE tiles of each strip, zero-padded at the right and bottom edges."""
    t = OUT_TILE
    for strip in strips:
        pad = np.zeros((t, -(-width // t) * t), dtype=strip.dtype)
        pad[: len(strip), :width] = strip
        for x in range(0, pad.shape[1], t):
            yield pad[:, x:x + t]


def _rechunk(blocks, rows_per_strip: int):
    """Re-cut row blocks into strips of exactly ``rows_per_strip`` rows (the last may be shorter)."""
    pending = []
    n = 0
    for _, block in blocks:
        pending.append(block)
        n += len(block)
        while n >= rows_per_strip:
            cat = np.concatenate(pending)
            yield cat[:rows_per_strip]
            pending, n = [cat[rows_per_strip:]], n - rows_per_strip
    if n:
        yield np.concatenate(pending)


def segment(ortho_path, model_path, out_path, cfg: SegmentConfig = SegmentConfig(), *, crs=None) -> dict:
    """Segment the orthophoto at ``ortho_path`` and write the mask.

    GeoTIFF in and out: streamed strip by strip (memory independent of the image size), the grid and CRS
    carried over (``crs``: the CRS of an orthophoto that names none; one that names another is kept, with
    a warning, as the mask lies on the orthophoto's grid). PNG/JPEG input (with an optional JSON sidecar) is read whole; PNG output is assembled in
    memory (uint8) and gets the sidecar when the input had a grid.
    """
    ortho_path, out_path = pathlib.Path(ortho_path), pathlib.Path(out_path)
    if not ortho_path.exists():
        raise InputDataError(f"{ortho_path}: file not found")
    runner = _Runner(model_path)
    grid = given = None
    if ortho_path.suffix.lower() in TIFF_SUFFIXES:
        source = GeoTiffSource(ortho_path)
        grid, given = source.info.grid, source.info.crs
    else:
        if ortho_path.with_suffix(".json").exists():
            r = read_raster(ortho_path)
            image, grid, given = r.array, r.grid, r.crs
        else:
            image = read_image(ortho_path)
        source = ArraySource(image if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2))
    if crs is not None and given is not None and not same_crs(crs, given):
        log.warning("%s is in %s, not %s (--crs): the mask keeps the orthophoto's grid and CRS", ortho_path,
                    crs_label(given), crs_label(crs))
    crs = given if given is not None else crs
    H, W = source.shape
    counts = {"trees": 0, "valid": 0}
    probability = cfg.output == "probability"
    tif_out = out_path.suffix.lower() in TIFF_SUFFIXES

    def convert(y, block):
        valid = source.valid(y, y + len(block))
        trees = block >= cfg.threshold
        if valid is not None:
            trees &= valid
        counts["trees"] += int(trees.sum())
        counts["valid"] += int(valid.sum()) if valid is not None else block.size
        if probability:
            p = block.astype(np.float32) if tif_out else np.round(block * 255).astype(np.uint8)
            if valid is not None:
                p = np.where(valid, p, np.nan if tif_out else 0).astype(p.dtype)
            return p
        return trees.astype(np.uint8) * 255

    try:
        if tif_out:
            if grid is None:
                raise InputDataError(f"{ortho_path}: no georeferencing to carry into {out_path.name}; write a .png")
            dtype = np.float32 if probability else np.uint8
            blocks = ((y, convert(y, b)) for y, b in predict_rows(source, runner, cfg))
            write_geotiff(out_path, _tiles(_rechunk(blocks, OUT_TILE), W), grid, crs=crs,
                          nodata=float("nan") if probability else None, shape=(H, W), dtype=dtype, tile=OUT_TILE)
        else:
            result = np.empty((H, W), dtype=np.uint8)
            for y, block in predict_rows(source, runner, cfg):
                result[y:y + len(block)] = convert(y, block)
            write_image(out_path, result)
            if grid is not None:
                write_grid_sidecar(out_path.with_suffix(".json"), grid, crs)
    finally:
        if hasattr(source, "close"):
            source.close()
    return {"width": W, "height": H, "tree_fraction": counts["trees"] / max(1, counts["valid"]),
            "valid_fraction": counts["valid"] / (H * W), "runtime": runner.kind, "crs": crs_text(crs)}
