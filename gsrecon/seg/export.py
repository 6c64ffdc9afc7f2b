"""``gsrecon export-onnx``: a trained checkpoint to ONNX (dynamic batch, height, width; opset 17),
checked against PyTorch with ONNX Runtime before anything is written."""

from __future__ import annotations

import pathlib

import numpy as np
import torch

from gsrecon.core.errors import GsreconError, InputDataError
from gsrecon.core.io.atomic import atomic_path
from gsrecon.seg.model import UNet, UNetConfig

PARITY_ATOL = 1e-4


class ExportError(GsreconError):
    pass


def load_checkpoint(path) -> UNet:
    """A UNet from a Lightning checkpoint (``TreeSegModule``) or a ``{"config", "state_dict"}`` file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputDataError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputDataError(f"{path}: not a readable checkpoint ({e})") from None
    if "hyper_parameters" in ckpt:
        h = ckpt["hyper_parameters"]
        cfg = UNetConfig(3, h["base_channels"], h["depth"], h["separable"], h["layer_norm"], h["reduce_1x1"])
        state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    elif "config" in ckpt:
        cfg = UNetConfig(**ckpt["config"])
        state = ckpt["state_dict"]
    else:
        raise InputDataError(f"{path}: neither a Lightning TreeSegModule checkpoint nor a gsrecon UNet file")
    model = UNet(cfg)
    model.load_state_dict(state)
    return model.eval()


def export_onnx(model: UNet, out, *, opset: int = 17, check_size: int = 64, seed: int = 0) -> float:
    """Export ``model`` to ``out``; returns the max |ONNX - PyTorch| on a random input.

    Raises ExportError (and writes nothing) when the difference exceeds 1e-4.
    """
    import onnxruntime as ort

    out = pathlib.Path(out)
    model = model.eval()
    m = 2 ** model.cfg.depth
    size = max(m, (check_size // m) * m)
    dummy = torch.rand(1, model.cfg.in_channels, size, size)
    with atomic_path(out) as tmp:
        torch.onnx.export(model, (dummy,), str(tmp), dynamo=False, opset_version=opset, input_names=["image"],
                          output_names=["logits"],
                          dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                        "logits": {0: "batch", 2: "height", 3: "width"}})
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        g = torch.Generator().manual_seed(seed)
        worst = 0.0
        for shape in ((1, size, size), (2, size * 2, size)):  # the dynamic axes really are dynamic
            x = torch.rand(shape[0], model.cfg.in_channels, shape[1], shape[2], generator=g)
            with torch.no_grad():
                ref = model(x).numpy()
            got = sess.run(None, {"image": x.numpy()})[0]
            worst = max(worst, float(np.abs(got - ref).max()))
        if worst > PARITY_ATOL:
            raise ExportError(f"ONNX Runtime output differs from PyTorch by {worst:.2e} > {PARITY_ATOL}: not written")
    return worst
