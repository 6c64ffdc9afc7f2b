"""``gsrecon segment``: sliding-window tree segmentation of an orthophoto of any size.

Tiles of ``tile_px`` (by default chosen per image, :func:`choose_tiling`) overlap by ``overlap_px``; each
tile's probabilities are weighted by a ramp that falls towards the tile edges (edges see less context)
and blended. Work proceeds in strips of tile rows; a GeoTIFF (any GDAL reads: JPEG, LZW, Deflate...
compressed, tiled or striped) is read strip by strip and the mask written tile by tile, so memory is
bounded by tile size x image width, whatever the height. The mask carries the orthophoto's grid and CRS; pixels the orthophoto marks
as nodata (or masked) are "no tree" in the mask and NaN in a probability map. Runs an ONNX model with
ONNX Runtime (CPU by default) or a PyTorch checkpoint.

GSD-aware: a model that records its training GSD (:class:`~gsrecon.seg.export.ModelMeta`) sees the
orthophoto at that GSD. Each tile is cut from the orthophoto at the ground size the model's tile covers,
resampled to the model's pixels (areas averaged when shrinking, bilinear when enlarging), and its
probabilities resampled back onto the orthophoto's grid before blending; within 5 % of the model's GSD
nothing is resampled. The model reads three bands: an orthophoto with another count (RGBA, RGB + near
infrared, greyscale) is refused unless ``bands`` names the three to use.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import numpy as np

from gsrecon.core.crs import crs_label, crs_text, same_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.rasters import (TIFF_SUFFIXES, GeoTiffReader, read_image, read_raster, write_geotiff,
                                     write_grid_sidecar, write_image)
from gsrecon.core.runtime import num_threads
from gsrecon.seg.config import TILE_RANGE_PX, SegmentConfig
from gsrecon.seg.data import rgb_levels, select_bands
from gsrecon.seg.export import ModelMeta, load_checkpoint

log = logging.getLogger(__name__)
GSD_TOLERANCE = 0.05    # relative: closer than this to the model's GSD, the orthophoto is not resampled


class _Runner:
    """An ONNX model (ONNX Runtime, CPU) or a PyTorch checkpoint, called on batches of tiles.

    ONNX Runtime runs a shape in a session of its own, with the model's free dimensions (batch, height,
    width) fixed to it, once that shape has come ``PROMOTE_AFTER`` times; until then, in the session with
    free dimensions. A fixed shape lets ONNX Runtime plan the graph and its memory for it: 2 x 448² tiles
    ran 1.1-1.2x faster (``tools/bench_treeseg_graph.py --static``), but a session costs about 0.1 s to
    create and run once, which a small image's few calls do not repay (``tools/bench_treeseg_tiling.py
    --sessions``). The two kinds of session agree within float32 rounding (at most 1.6e-6 in probability on
    the shipped models: ``tests/tolerances.py``, ``onnx_fixed_shapes``)."""

    PROMOTE_AFTER = 8     # calls of one shape that earn it a session of its own
    MAX_SESSIONS = 4      # such sessions kept at once (the least recently used dropped)

    def __init__(self, model_path):
        model_path = pathlib.Path(model_path)
        if not model_path.is_file():
            raise InputDataError(f"{model_path}: model not found")
        if model_path.suffix.lower() == ".onnx":
            self.path = model_path
            self.sess = self._session(None)
            self.input = self.sess.get_inputs()[0]
            self.sessions: dict = {}
            self.calls: dict = {}
            self.multiple = 16
            self.kind = "onnx"
            self.meta = ModelMeta.from_props(self.sess.get_modelmeta().custom_metadata_map)
        else:
            import torch

            torch.set_num_threads(num_threads())
            self.model = load_checkpoint(model_path)
            self.multiple = 2 ** self.model.cfg.depth
            self.kind = "torch"
            self.meta = self.model.meta

    def _session(self, shape):
        """An ONNX Runtime session; with ``shape``, the input's named free dimensions fixed to it."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = num_threads()
        opts.inter_op_num_threads = 1
        if shape is not None:
            for dim, size in zip(self.input.shape, shape):
                if isinstance(dim, str) and dim:
                    opts.add_free_dimension_override_by_name(dim, int(size))
        return ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])

    def _session_for(self, shape):
        sess = self.sessions.pop(shape, None)
        if sess is None:
            self.calls[shape] = self.calls.get(shape, 0) + 1
            if self.calls[shape] < self.PROMOTE_AFTER:
                return self.sess
            self._release_free_arena(shape[1])
            sess = self._session(shape)
            if len(self.sessions) >= self.MAX_SESSIONS:
                self.sessions.pop(next(iter(self.sessions)))
        self.sessions[shape] = sess
        return sess

    def _release_free_arena(self, channels: int):
        """Hand back the memory the session with free dimensions holds for its largest runs (a run of one
        small tile, its arena shrunk at the end): at 4096² the peak RSS then rises 543 MB, against 714 MB
        with both sessions' arenas held (``tools/bench_treeseg.py``, docs/benchmarks.md)."""
        import onnxruntime as ort

        opts = ort.RunOptions()
        opts.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        m = self.multiple
        self.sess.run(None, {self.input.name: np.zeros((1, channels, m, m), np.float32)}, opts)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """[B, 3, H, W] float32 -> probabilities [B, H, W]."""
        if self.kind == "onnx":
            logits = self._session_for(x.shape).run(None, {self.input.name: x})[0]
        else:
            import torch

            with torch.no_grad():
                logits = self.model(torch.from_numpy(x)).numpy()
        return 1.0 / (1.0 + np.exp(-logits[:, 0]))


class _Resampled:
    """A runner that takes tiles of ``t_in`` orthophoto pixels, shows them to ``runner`` at ``t_model``
    pixels and returns the probabilities at ``t_in`` again."""

    def __init__(self, runner: _Runner, t_in: int, t_model: int):
        self.runner, self.t_in, self.t_model = runner, t_in, t_model
        self.multiple = 1
        self.kind = runner.kind

    def __call__(self, x: np.ndarray) -> np.ndarray:
        import cv2

        down = cv2.INTER_AREA if self.t_model < self.t_in else cv2.INTER_LINEAR
        xm = np.stack([cv2.resize(np.ascontiguousarray(t.transpose(1, 2, 0)), (self.t_model, self.t_model),
                                  interpolation=down) for t in x]).transpose(0, 3, 1, 2)
        p = self.runner(np.ascontiguousarray(xm, dtype=np.float32))
        return np.stack([cv2.resize(q, (self.t_in, self.t_in), interpolation=cv2.INTER_LINEAR) for q in p])


BATCH_PIXELS = 2 ** 18         # pixels per ONNX Runtime call when the batch is chosen


def _tile_count(length: int, tile: int, step: int) -> int:
    """Tiles of ``tile`` px every ``step`` px covering ``length`` px (as :func:`predict_rows` lays them)."""
    return 1 if length <= tile else int(np.ceil((length - tile) / step)) + 1


def tiled_pixels(height: int, width: int, tile: int, overlap: int) -> int:
    """Pixels the model sees when an image of ``height`` x ``width`` is cut into tiles of ``tile`` px."""
    step = tile - overlap
    return _tile_count(height, tile, step) * _tile_count(width, tile, step) * tile * tile


def choose_tiling(cfg: SegmentConfig, height: int, width: int, multiple: int) -> SegmentConfig:
    """``cfg`` with its tile size and batch chosen where they are None, for an image of ``height`` x
    ``width`` model pixels.

    The time of a tiled prediction follows the pixels the model sees, at batches of about 2^18 pixels,
    for tiles of 256-512 px: the tile size is the one of :data:`TILE_RANGE_PX` (multiples of 32 and of
    ``multiple``) whose tiles hold the fewest pixels, the smallest on a tie. On a 4096² image: 448 px,
    20.1 MPix seen, against 23.7 MPix with 256 px tiles. The batch holds about :data:`BATCH_PIXELS`,
    and at least 2 tiles: calls of one tile were slower on 2 CPU threads
    (``tools/bench_treeseg_tiling.py --fixed 448:1``)."""
    tile = cfg.tile_px
    if tile is None:
        unit = int(np.lcm(32, multiple))
        sizes = [t for t in range(TILE_RANGE_PX[0], TILE_RANGE_PX[1] + 1) if t % unit == 0 and t > cfg.overlap_px]
        tile = min(sizes, key=lambda t: (tiled_pixels(height, width, t, cfg.overlap_px), t))
    batch = cfg.batch_size if cfg.batch_size is not None else max(2, BATCH_PIXELS // (tile * tile))
    return dataclasses.replace(cfg, tile_px=tile, batch_size=batch)


def at_model_gsd(runner: _Runner, cfg: SegmentConfig, gsd_m: float | None, source: str = "the orthophoto",
                 shape: tuple[int, int] | None = None):
    """``(runner, cfg, scale)`` that segment an orthophoto of ``gsd_m`` (and ``shape``, rows x columns) at
    the model's GSD: tile and overlap in orthophoto pixels (a tile size or batch left to choose is chosen
    for the image at the model's GSD, :func:`choose_tiling`), and the orthophoto-to-model pixel ratio (1.0:
    not resampled)."""
    model_gsd = runner.meta.gsd_m
    to_model = gsd_m / model_gsd if model_gsd is not None and gsd_m is not None else 1.0
    if cfg.tile_px is None or cfg.batch_size is None:
        if shape is None:
            raise ValueError("choosing the tiling needs the image's shape")
        cfg = choose_tiling(cfg, max(1, round(shape[0] * to_model)), max(1, round(shape[1] * to_model)),
                            runner.multiple)
    if cfg.tile_px % runner.multiple:
        raise InputDataError(f"tile_px must be a multiple of {runner.multiple}")
    if model_gsd is None or gsd_m is None:
        if model_gsd is not None:
            log.warning("%s has no ground sample distance: taken to be the model's, %g m", source, model_gsd)
        return runner, cfg, 1.0
    scale = gsd_m / model_gsd
    if abs(scale - 1.0) <= GSD_TOLERANCE:
        return runner, cfg, 1.0
    t_in = max(4, int(round(cfg.tile_px / scale)))
    overlap = int(round(cfg.overlap_px / scale))
    log.info("%s at %g m, the model at %g m: tiles of %d px resampled to %d", source, gsd_m, model_gsd, t_in,
             cfg.tile_px)
    return _Resampled(runner, t_in, cfg.tile_px), dataclasses.replace(cfg, tile_px=t_in, overlap_px=overlap), scale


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

    def __init__(self, path, bands: tuple[int, ...] | None = None, rescale: str = "auto"):
        self.reader = GeoTiffReader(path)
        self.shape = self.reader.shape
        self.info = self.reader.info
        self.bands = bands
        self.levels = None
        try:
            if self.info.dtype != "uint8" and rescale != "never":   # levels from the whole image, decimated
                a, valid = self.reader.decimated()
                self.levels = rgb_levels(a, self.reader.path, bands, valid, rescale)
            self.rows(0, 1)                     # the band count and type checked before any work
        except InputDataError:
            self.reader.close()
            raise

    def rows(self, y0: int, y1: int) -> np.ndarray:
        a, _ = self.reader.read(y0, y1)
        return select_bands(a, self.reader.path, self.bands, self.levels)

    def valid(self, y0: int, y1: int) -> np.ndarray | None:
        return self.reader.valid(y0, y1)

    def close(self):
        self.reader.close()


def _batch(tiles) -> np.ndarray:
    """[B, 3, t, t] float32 in [0, 1] from tiles [t, t, 3] (uint8): one pass converts and transposes, one
    scales in place."""
    batch = np.empty((len(tiles), 3) + tiles[0].shape[:2], dtype=np.float32)
    for out, tile in zip(batch, tiles):
        out[...] = tile.transpose(2, 0, 1)
    return np.divide(batch, 255.0, out=batch)


def predict_rows(source, runner: _Runner, cfg: SegmentConfig):
    """Yield ``(y0, probabilities [rows, W] float32)`` blocks, top to bottom.

    Working memory: one strip of ``tile_px`` input rows and the blending buffers of
    ``tile_px + step`` rows, whatever the image height. Borders are padded by reflection.
    """
    H, W = source.shape
    if cfg.tile_px is None or cfg.batch_size is None:
        cfg = choose_tiling(cfg, H, W, runner.multiple)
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
            probs.append(runner(_batch(tiles[b:b + cfg.batch_size])))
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


def predict(image: np.ndarray, runner: _Runner, cfg: SegmentConfig, gsd_m: float | None = None) -> np.ndarray:
    """Tree probability [H, W] float32 for an RGB uint8 image [H, W, 3] held in memory, of ``gsd_m``
    (None: the model's)."""
    runner, cfg, _ = (at_model_gsd(runner, cfg, gsd_m, shape=image.shape[:2]) if gsd_m is not None
                      else (runner, cfg, 1.0))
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
    meta = runner.meta
    grid = given = None
    if ortho_path.suffix.lower() in TIFF_SUFFIXES:
        source = GeoTiffSource(ortho_path, cfg.bands, cfg.rescale)
        grid, given = source.info.grid, source.info.crs
    else:
        if ortho_path.with_suffix(".json").exists():
            r = read_raster(ortho_path)
            image, grid, given = r.array, r.grid, r.crs
        else:
            image = read_image(ortho_path)
        levels = rgb_levels(image, ortho_path, cfg.bands, None, cfg.rescale)
        source = ArraySource(select_bands(image, ortho_path, cfg.bands, levels))
    runner, cfg, scale = at_model_gsd(runner, cfg, grid.gsd_m if grid else None, str(ortho_path), source.shape)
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
            "valid_fraction": counts["valid"] / (H * W), "runtime": runner.kind, "crs": crs_text(crs),
            "model_gsd_m": meta.gsd_m, "resampled": scale != 1.0,
            "tile_px": cfg.tile_px, "batch_size": cfg.batch_size}
