"""``gsrecon export-onnx``: a trained checkpoint to ONNX (dynamic batch, height, width; opset 17),
checked against PyTorch with ONNX Runtime before anything is written.

A model carries what its input must be (:class:`ModelMeta`): the GSD it was trained at, its bands and
their normalisation. They travel in the checkpoint (``meta``, or the Lightning hyper-parameters) and in the
ONNX file's metadata (``gsrecon.gsd_m``, ``gsrecon.bands``, ``gsrecon.normalisation``)."""

from __future__ import annotations

import copy
import dataclasses
import json
import pathlib

import numpy as np
import torch

from gsrecon.core.errors import GsreconError, InputDataError
from gsrecon.core.io.atomic import atomic_path
from gsrecon.seg.model import UNet, UNetConfig, fold_centring, fold_scale

PARITY_ATOL = 1e-4


class ExportError(GsreconError):
    pass


@dataclasses.dataclass(frozen=True)
class ModelMeta:
    gsd_m: float | None = None          # the GSD the model was trained at (None: unknown, no resampling)
    bands: str = "RGB"
    normalisation: str = "value / 255"

    def to_props(self) -> dict:
        return {f"gsrecon.{k}": json.dumps(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_props(cls, props: dict) -> "ModelMeta":
        known = {f.name for f in dataclasses.fields(cls)}
        vals = {k[len("gsrecon."):]: json.loads(v) for k, v in props.items() if k.startswith("gsrecon.")}
        return cls(**{k: v for k, v in vals.items() if k in known})


def load_checkpoint(path) -> UNet:
    """A UNet from a Lightning checkpoint (``TreeSegModule``) or a ``{"config", "state_dict"[, "meta"]}``
    file; its :class:`ModelMeta` is ``model.meta``."""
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
        meta = ModelMeta(gsd_m=h.get("gsd_m"))
    elif "config" in ckpt:
        cfg = UNetConfig(**ckpt["config"])
        state = ckpt["state_dict"]
        meta = ModelMeta(**ckpt.get("meta", {}))
    else:
        raise InputDataError(f"{path}: neither a Lightning TreeSegModule checkpoint nor a gsrecon UNet file")
    model = UNet(cfg)
    model.load_state_dict(state)
    model.meta = meta
    return model.eval()


def save_weights(model: UNet, out, **extra) -> None:
    """``model`` as a ``{"config", "state_dict", "meta", **extra}`` file (what ``models/*.pt`` hold)."""
    out = pathlib.Path(out)
    with atomic_path(out) as tmp:
        torch.save({"config": dataclasses.asdict(model.cfg), "state_dict": model.state_dict(),
                    "meta": dataclasses.asdict(getattr(model, "meta", ModelMeta())), **extra}, str(tmp))


def read_onnx_meta(path) -> ModelMeta:
    """The :class:`ModelMeta` of an ONNX model file (defaults where it records none)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return ModelMeta.from_props(sess.get_modelmeta().custom_metadata_map)


def export_onnx(model: UNet, out, *, opset: int = 17, check_size: int = 64, seed: int = 0) -> float:
    """Export ``model`` to ``out``; returns the max |ONNX - PyTorch| on random inputs.

    What is exported is the model with its LayerNorms' centring folded into the convolutions that feed them
    (:func:`~gsrecon.seg.model.fold_centring`) and, with ``reduce_1x1``, their scales into the convolutions
    they feed (:func:`~gsrecon.seg.model.fold_scale`). The check compares ONNX Runtime's float32 output with
    ``model`` itself run in float64, so the difference is the exported model's own rounding error.
    Raises ExportError (and writes nothing) when it exceeds 1e-4.
    """
    import onnxruntime as ort

    out = pathlib.Path(out)
    model = model.eval()
    m = 2 ** model.cfg.depth
    size = max(m, (check_size // m) * m)
    dummy = torch.rand(1, model.cfg.in_channels, size, size)
    with atomic_path(out) as tmp:
        graph = fold_centring(model) if model.cfg.layer_norm else model
        if model.cfg.layer_norm and model.cfg.reduce_1x1:
            graph = fold_scale(graph)
        torch.onnx.export(graph, (dummy,), str(tmp), dynamo=False, opset_version=opset, input_names=["image"],
                          output_names=["logits"],
                          dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                        "logits": {0: "batch", 2: "height", 3: "width"}})
        import onnx

        proto = onnx.load(str(tmp))
        for k, v in getattr(model, "meta", ModelMeta()).to_props().items():
            proto.metadata_props.add(key=k, value=v)
        onnx.save(proto, str(tmp))
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        g = torch.Generator().manual_seed(seed)
        exact = copy.deepcopy(model).double()
        worst = 0.0
        for shape in ((1, size, size), (2, size * 2, size)):  # the dynamic axes really are dynamic
            x = torch.rand(shape[0], model.cfg.in_channels, shape[1], shape[2], generator=g)
            with torch.no_grad():
                ref = exact(x.double()).numpy()
            got = sess.run(None, {"image": x.numpy()})[0]
            worst = max(worst, float(np.abs(got - ref).max()))
        if worst > PARITY_ATOL:
            raise ExportError(f"ONNX Runtime output differs from PyTorch by {worst:.2e} > {PARITY_ATOL}: not written")
    return worst
