"""What ``gsrecon fit`` writes and ``gsrecon export`` reads: ``blocks.json``, ``fit.json``, the blocks'
Gaussians (each cropped to the box it keeps when the blocks are merged) and the SfM camera centres."""

from __future__ import annotations

import pathlib

import numpy as np
import torch

from gsrecon.core.crs import parse_crs
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json
from gsrecon.sfm.colmap import load_model
from gsrecon.splat.gaussians import PARAM_NAMES, Gaussians


def read_blocks(blocks_json) -> dict:
    path = pathlib.Path(blocks_json)
    if path.is_dir():
        path = path / "blocks.json"
    data = read_json(path)
    if "blocks" not in data or "sfm" not in data:
        raise InputDataError(f"{path}: not a blocks.json (expected keys 'sfm' and 'blocks')")
    data["_path"] = str(path)
    return data


def camera_centres(sfm_dir, model=None) -> dict:
    """Name -> camera centre (x, y, z) of every registered image of the SfM model."""
    import numpy as np

    rec, _ = model or load_model(sfm_dir)
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            m = np.asarray(im.cam_from_world().matrix())
            out[im.name] = -m[:, :3].T @ m[:, 3]
    return out


def read_fit(fit_dir) -> dict:
    fit_dir = pathlib.Path(fit_dir)
    data = read_json(fit_dir / "fit.json")
    blocks = [b for b in data.get("blocks", []) if b.get("status") == "ok" and b.get("gaussians")]
    if not blocks:
        raise InputDataError(f"{fit_dir / 'fit.json'}: no fitted block to export")
    for b in blocks:
        if not (fit_dir / b["gaussians"]).exists():
            raise InputDataError(f"{fit_dir / b['gaussians']}: Gaussian file missing (was the fit interrupted?)")
    return {**data, "blocks": blocks, "_dir": fit_dir}


def crop_box(block: dict, blocks: list[dict]) -> list[float]:
    """The box a fitted block keeps when blocks are merged: its core box, with every side that no
    other fitted block continues opened to infinity, so the scene's outer blocks keep what their
    views saw beyond the sparse points' bounding box (or beside a block that could not be fitted)."""
    x0, y0, x1, y1 = block["core_box"]
    tol = 1e-6 * max(1.0, x1 - x0, y1 - y0)
    others = [b["core_box"] for b in blocks]       # a box never continues itself

    def continued(side: int) -> bool:
        # side 0 = west (xmin), 1 = south, 2 = east, 3 = north; a neighbour starts where this one ends
        lo, hi = (1, 3) if side in (0, 2) else (0, 2)                   # the extent along the side
        for o in others:
            if abs(o[(side + 2) % 4] - block["core_box"][side]) <= tol and \
                    min(o[hi], block["core_box"][hi]) - max(o[lo], block["core_box"][lo]) > tol:
                return True
        return False

    inf = float("inf")
    return [x0 if continued(0) else -inf, y0 if continued(1) else -inf,
            x1 if continued(2) else inf, y1 if continued(3) else inf]


def load_block_gaussians(fit: dict, block: dict, crop: bool = True):
    """The block's Gaussians in its local frame (origin in ``block['origin']``), cropped to its
    :func:`crop_box` when ``crop``."""

    origin = np.asarray(block["origin"], dtype=np.float64)
    g = Gaussians.from_ply(fit["_dir"] / block["gaussians"], origin=origin)
    if crop:
        box = np.asarray(crop_box(block, fit["blocks"])) - np.array([origin[0], origin[1], origin[0], origin[1]])
        m = g.means.detach()
        keep = (m[:, 0] >= box[0]) & (m[:, 0] < box[2]) & (m[:, 1] >= box[1]) & (m[:, 1] < box[3])
        with torch.no_grad():
            g = Gaussians(*(getattr(g, n)[keep] for n in PARAM_NAMES), max_sh_degree=g.max_sh_degree)
    return g, origin


def merged_gaussians(fit: dict):
    """All blocks' Gaussians of a fit (:func:`read_fit`), each cropped to its :func:`crop_box`, in one
    local frame (the first block's origin); returns (gaussians, origin)."""

    parts, origin = [], None
    for b in fit["blocks"]:
        g, o = load_block_gaussians(fit, b, crop=True)
        if origin is None:
            origin = o
        with torch.no_grad():
            g.means.data += torch.tensor(o - origin, dtype=torch.float32, device=g.means.device)
        parts.append(g)
    degree = min(p.max_sh_degree for p in parts)
    with torch.no_grad():
        tensors = [torch.cat([getattr(p, n) if n != "sh_rest" else p.sh_rest[:, :(degree + 1) ** 2 - 1]
                              for p in parts]) for n in PARAM_NAMES]
    return Gaussians(*tensors, max_sh_degree=degree), origin


def model_crs(fit: dict):
    """The CRS of the SfM model a fit stands on (``sfm.json``), None where it names none."""
    sfm_json = pathlib.Path(fit["sfm"]) / "sfm.json"
    return parse_crs(read_json(sfm_json).get("crs"), str(sfm_json)) if sfm_json.is_file() else None
