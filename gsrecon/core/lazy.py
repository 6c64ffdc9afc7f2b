"""Names imported when first used, so that ``gsrecon --version``, ``gsrecon STAGE --help`` and a stage's own
run load only what they need (torch, Lightning, matplotlib, ONNX Runtime and Ray take seconds each).

* :func:`package_face`: the ``__getattr__`` and ``__dir__`` of a package's ``__init__`` (PEP 562). The
  package re-exports its public names without importing their modules until a name is read.
* :func:`resolve`: a ``"module:attribute"`` reference (the stage table's ``run``), imported when called.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any, Callable


def package_face(package: str, names: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the package ``package``: ``names`` maps each public name to the
    submodule (relative to the package) that defines it."""

    def __getattr__(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{names[name]}"), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(names) | set(vars(sys.modules[package])))

    return __getattr__, __dir__


def resolve(ref: str) -> Any:
    """The object a ``"package.module:attribute"`` reference names, its module imported now."""
    module, _, attr = ref.partition(":")
    if not module or not attr:
        raise ValueError(f"{ref!r} is not a 'module:attribute' reference")
    return getattr(importlib.import_module(module), attr)
