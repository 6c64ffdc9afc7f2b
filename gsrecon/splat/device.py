"""The torch device of the fit and the export, from the config's ``device``: ``auto`` (the first CUDA
GPU torch sees, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``.

Every tensor of the splatting code is made on the device of the tensors it works on, never on torch's
default device; random draws come from seeded CPU generators and are moved, so a seed gives the same
draws on every device. ``tests/test_device.py`` checks both on the CPU.
"""

from __future__ import annotations

import torch

from gsrecon.core.errors import ConfigError
from gsrecon.splat.config import DEVICES


def resolve_device(spec: str | None = "auto") -> torch.device:
    """The device ``spec`` names; ``cuda`` without a GPU visible to torch is a :class:`ConfigError`."""
    s = (spec or "auto").strip().lower()
    if s == "auto":
        return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    if s == "cpu":
        return torch.device("cpu")
    if s == "cuda" or s.startswith("cuda:"):
        index = 0
        if s != "cuda":
            try:
                index = int(s[5:])
            except ValueError:
                raise ConfigError(f"device {spec!r}: the GPU index must be an integer ({DEVICES})") from None
        if not torch.cuda.is_available():
            raise ConfigError(f"device {spec!r}: torch sees no CUDA GPU (torch {torch.__version__}, "
                              f"CUDA build {torch.version.cuda or 'none'}); use device cpu or auto")
        n = torch.cuda.device_count()
        if not 0 <= index < n:
            raise ConfigError(f"device {spec!r}: torch sees {n} GPU(s), cuda:0 to cuda:{n - 1}")
        return torch.device("cuda", index)
    raise ConfigError(f"unknown device {spec!r}; choose {DEVICES}")


def trainer_device(device: torch.device) -> dict:
    """Lightning ``Trainer`` arguments that train on ``device``."""
    if device.type == "cuda":
        return {"accelerator": "gpu", "devices": [device.index or 0]}
    return {"accelerator": "cpu", "devices": 1}

