"""``gsrecon segment``: sliding-window tree segmentation of an orthophoto of any size.

Tiles of ``tile_px`` overlap by ``overlap_px``; each tile's probabilities are weighted by a
ramp that falls towards the tile edges (edges see less context) and blended. Work proceeds
in strips of tile rows, so working memory is bounded by the tile size and the image width
(plus the input and the uint8/float16 output). Runs an ONNX model with ONNX Runtime (CPU by
default) or a PyTorch checkpoint.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Literal

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.runtime import num_threads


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

            from gsrecon.seg.export import load_checkpoint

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


def predict(image: np.ndarray, runner: _Runner, cfg: SegmentConfig) -> np.ndarray:
    """Tree probability [H, W] float32 for an RGB uint8 image [H, W, 3]."""
    H, W = image.shape[:2]
    t = cfg.tile_px
    m = runner.multiple
    if t % m:
        raise InputDataError(f"tile_px must be a multiple of {m}")
    step = t - cfg.overlap_px
    if step <= 0:
        raise InputDataError("overlap_px must be smaller than tile_px")
    # pad the image so tiles cover it exactly (reflection keeps context at the borders)
    ph = max(t, int(np.ceil((H - t) / step)) * step + t) if H > t else t
    pw = max(t, int(np.ceil((W - t) / step)) * step + t) if W > t else t
    padded = np.pad(image, ((0, ph - H), (0, pw - W), (0, 0)), mode="reflect" if min(H, W) > 1 else "edge")
    wy, wx = _ramp(t, cfg.overlap_px), _ramp(t, cfg.overlap_px)
    weight = np.outer(wy, wx)
    out = np.empty((H, W), dtype=np.float32)
    rows = list(range(0, ph - t + 1, step))
    cols = list(range(0, pw - t + 1, step))
    acc = np.zeros((t + step, pw), dtype=np.float32)
    wacc = np.zeros((t + step, pw), dtype=np.float32)
    for ri, y in enumerate(rows):
        tiles = [padded[y:y + t, x:x + t] for x in cols]
        probs = []
        for b in range(0, len(tiles), cfg.batch_size):
            batch = np.stack(tiles[b:b + cfg.batch_size]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
            probs.append(runner(np.ascontiguousarray(batch)))
        probs = np.concatenate(probs)
        # the strip buffer holds rows [y, y + t + step): accumulate this tile row
        for p, x in zip(probs, cols):
            acc[:t, x:x + t] += p * weight
            wacc[:t, x:x + t] += weight
        done = step if ri < len(rows) - 1 else t       # rows no later tile touches
        y_end = min(H, y + done)
        if y < H:
            out[y:y_end] = acc[:y_end - y, :W] / np.maximum(wacc[:y_end - y, :W], 1e-6)
        acc = np.roll(acc, -done, axis=0)
        wacc = np.roll(wacc, -done, axis=0)
        acc[-done:] = 0
        wacc[-done:] = 0
    return out


def segment(ortho_path, model_path, out_path, cfg: SegmentConfig = SegmentConfig()) -> dict:
    """Segment the orthophoto at ``ortho_path``; write the mask (GeoTIFF keeps the georeferencing)."""
    from gsrecon.core.io.rasters import read_image, read_raster, write_geotiff, write_image

    ortho_path, out_path = pathlib.Path(ortho_path), pathlib.Path(out_path)
    grid = None
    if ortho_path.suffix.lower() in (".tif", ".tiff") or ortho_path.with_suffix(".json").exists():
        image, grid = read_raster(ortho_path)
    else:
        image = read_image(ortho_path)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3]
    runner = _Runner(model_path)
    prob = predict(image, runner, cfg)
    result = prob if cfg.output == "probability" else ((prob >= cfg.threshold).astype(np.uint8) * 255)
    if out_path.suffix.lower() in (".tif", ".tiff"):
        if grid is None:
            raise InputDataError(f"{ortho_path}: no georeferencing to carry into {out_path.name}; write a .png")
        write_geotiff(out_path, result, grid)
    else:
        if cfg.output == "probability":
            result = np.round(prob * 255).astype(np.uint8)
        write_image(out_path, result)
        if grid is not None:
            from gsrecon.core.io.atomic import write_json

            write_json(out_path.with_suffix(".json"), grid.to_json())
    return {"width": image.shape[1], "height": image.shape[0], "tree_fraction": float((prob >= cfg.threshold).mean()),
            "runtime": runner.kind}
