"""Labelled orthophotos -> training tiles, split by area, with joint image + mask augmentation.

A data root is either a ``gsrecon synth`` folder (``ortho/ortho.tif`` + ``ortho/trees.png``) or a
folder with ``images/NAME.{tif,png,jpg}`` and ``masks/NAME.png`` of the same size. Masks hold
{0, 1} or {0, 255}.

Split by area: in every image the right-most ``val_fraction`` of the columns is validation; a
training tile lies entirely left of it, a validation tile entirely inside it, so no pixel is on
both sides.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.rasters import read_image

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")


@dataclasses.dataclass
class LabelledImage:
    name: str
    image: np.ndarray   # [H, W, 3] uint8
    mask: np.ndarray    # [H, W] uint8 in {0, 1}


def load_mask(path) -> np.ndarray:
    m = read_image(path, grayscale=True)
    values = set(np.unique(m).tolist())
    if values <= {0, 1}:
        return m.astype(np.uint8)
    if values <= {0, 255}:
        return (m // 255).astype(np.uint8)
    raise InputDataError(f"{path}: mask values must be {{0, 1}} or {{0, 255}}, found {sorted(values)[:6]}")


def load_pair(image_path, mask_path) -> LabelledImage:
    image_path, mask_path = pathlib.Path(image_path), pathlib.Path(mask_path)
    img = read_image(image_path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3].astype(np.uint8)
    mask = load_mask(mask_path)
    if mask.shape != img.shape[:2]:
        raise InputDataError(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]} but {image_path.name} is "
                             f"{img.shape[1]}x{img.shape[0]}")
    return LabelledImage(image_path.stem if image_path.stem != "ortho" else image_path.parent.parent.name, img, mask)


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


def tile_origins(width: int, height: int, tile: int, stride: int, x_lo: int, x_hi: int) -> list[tuple[int, int]]:
    """Top-left corners of tiles lying inside columns [x_lo, x_hi)."""
    if x_hi - x_lo < tile or height < tile:
        return []
    xs = list(range(x_lo, x_hi - tile + 1, stride))
    if xs[-1] != x_hi - tile:
        xs.append(x_hi - tile)
    ys = list(range(0, height - tile + 1, stride))
    if ys[-1] != height - tile:
        ys.append(height - tile)
    return [(x, y) for y in ys for x in xs]


class TileDataset(torch.utils.data.Dataset):
    """Tiles of labelled images; ``augment`` applies flips, 90-degree turns, colour jitter, scale."""

    def __init__(self, images: list[LabelledImage], tiles: list[tuple[int, int, int]], tile: int, augment: bool,
                 seed: int = 0):
        self.images, self.tiles, self.tile, self.augment, self.seed = images, tiles, tile, augment, seed
        self.epoch = 0

    def __len__(self):
        return len(self.tiles)

    def __getitem__(self, i):
        k, x, y = self.tiles[i]
        im, t = self.images[k], self.tile
        rng = np.random.default_rng([self.seed, self.epoch, i])
        if self.augment and rng.random() < 0.5:  # scale: crop a larger/smaller window and resize to the tile
            s = rng.uniform(0.8, 1.25)
            w = int(round(t * s))
            H, W = im.mask.shape
            w = min(w, H, W)
            x0 = int(np.clip(x + (t - w) // 2, 0, W - w))
            y0 = int(np.clip(y + (t - w) // 2, 0, H - w))
            import cv2

            img = cv2.resize(im.image[y0:y0 + w, x0:x0 + w], (t, t), interpolation=cv2.INTER_LINEAR)
            msk = cv2.resize(im.mask[y0:y0 + w, x0:x0 + w], (t, t), interpolation=cv2.INTER_NEAREST)
        else:
            img = im.image[y:y + t, x:x + t]
            msk = im.mask[y:y + t, x:x + t]
        img = img.astype(np.float32) / 255.0
        msk = msk.astype(np.float32)
        if self.augment:
            if rng.random() < 0.5:
                img, msk = img[:, ::-1], msk[:, ::-1]
            if rng.random() < 0.5:
                img, msk = img[::-1], msk[::-1]
            k90 = int(rng.integers(4))
            img, msk = np.rot90(img, k90), np.rot90(msk, k90)
            # colour jitter: brightness, contrast, saturation
            img = img * rng.uniform(0.85, 1.15)
            mean = img.mean()
            img = (img - mean) * rng.uniform(0.85, 1.15) + mean
            grey = img.mean(axis=2, keepdims=True)
            img = (img - grey) * rng.uniform(0.85, 1.15) + grey
            img = np.clip(img, 0, 1)
        x_t = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
        y_t = torch.from_numpy(np.ascontiguousarray(msk))[None]
        return x_t, y_t


def split_tiles(images: list[LabelledImage], tile: int, stride: int, val_fraction: float):
    train, val = [], []
    for k, im in enumerate(images):
        H, W = im.mask.shape
        split = int(round(W * (1 - val_fraction)))
        train += [(k, x, y) for x, y in tile_origins(W, H, tile, stride, 0, split)]
        val += [(k, x, y) for x, y in tile_origins(W, H, tile, stride, split, W)]
    return train, val
