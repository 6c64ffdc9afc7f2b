"""Typed, frozen dataclass configs loaded from YAML, strictly.

YAML lives only at the edges: a stage takes its dataclass, never a dict. Unknown keys
and wrong types are :class:`~gsrecon.core.errors.ConfigError` naming the key and the
file. CLI overrides are ``key.sub=value`` strings whose value is parsed as YAML.

Supported field types: ``bool``, ``int``, ``float``, ``str``, ``pathlib.Path``,
``Literal[...]``, ``Optional[T]``, ``tuple[T, ...]``, ``tuple[T1, T2]``, ``list[T]``,
``dict[str, T]`` and nested dataclasses.
"""

from __future__ import annotations

import dataclasses
import pathlib
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

from gsrecon.core.errors import ConfigError

T = TypeVar("T")


def _where(source: str | None, key: str) -> str:
    return f"{key!r} in {source}" if source else repr(key)


def _coerce(value: Any, tp: Any, key: str, source: str | None) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, source)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{_where(source, key)}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{_where(source, key)}: {value!r} is not one of {choices}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{_where(source, key)}: expected a mapping, got {type(value).__name__}")
        return from_dict(tp, value, source=source, prefix=key + ".")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_where(source, key)}: expected a list, got {type(value).__name__} {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigError(f"{_where(source, key)}: expected {len(args)} items, got {len(value)}")
            items = [_coerce(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_tp = args[0] if args else Any
            items = [_coerce(v, item_tp, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{_where(source, key)}: expected a mapping, got {type(value).__name__}")
        vt = args[1] if args else Any
        return {str(k): _coerce(v, vt, f"{key}.{k}", source) for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{_where(source, key)}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{_where(source, key)}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{_where(source, key)}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{_where(source, key)}: expected a string, got {value!r}")
    if tp is pathlib.Path:
        if isinstance(value, (str, pathlib.Path)):
            return pathlib.Path(value)
        raise ConfigError(f"{_where(source, key)}: expected a path, got {value!r}")
    raise ConfigError(f"{_where(source, key)}: unsupported config type {tp!r}")  # pragma: no cover


def from_dict(cls: type[T], data: dict, *, source: str | None = None, prefix: str = "",
              base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; keys missing from ``data`` come from ``base``
    (or the field defaults). Unknown keys raise :class:`ConfigError`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source or 'config'}: top level must be a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key {_where(source, prefix + unknown[0])}; "
            f"valid keys: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in data.items():
        field_tp = hints[name]
        if base is not None and dataclasses.is_dataclass(field_tp) and isinstance(value, dict):
            kwargs[name] = from_dict(field_tp, value, source=source, prefix=prefix + name + ".",
                                     base=getattr(base, name))
        else:
            kwargs[name] = _coerce(value, field_tp, prefix + name, source)
    try:
        if base is not None:
            return dataclasses.replace(base, **kwargs)
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source or 'config'}: {e}") from None


def to_dict(cfg: Any) -> Any:
    """Plain YAML/JSON-ready data for a config (tuples become lists, paths strings)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, pathlib.Path):
        return str(cfg)
    return cfg


def read_yaml(path: str | pathlib.Path) -> dict:
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    return {} if data is None else data


def parse_overrides(items: list[str] | None) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (values parsed as YAML)."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def merge(a: dict, b: dict) -> dict:
    """Deep merge: values of ``b`` override ``a``."""
    out = dict(a)
    for k, v in b.items():
        out[k] = merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def load_config(cls: type[T], path: str | pathlib.Path | None = None, overrides: list[str] | dict | None = None,
                *, base: T | None = None, section: str | None = None) -> T:
    """Load ``cls`` from an optional YAML ``path`` (its ``section`` if given), apply ``overrides``.

    Keys absent from the file keep the values of ``base`` (or the dataclass defaults).
    """
    data: dict = {}
    source = None
    if path is not None:
        source = str(path)
        data = read_yaml(path)
        if section is not None:
            if not isinstance(data, dict):
                raise ConfigError(f"{source}: top level must be a mapping")
            data = data.get(section, {}) or {}
    if overrides:
        ov = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
        data = merge(data, ov)
        source = f"{source} + command-line overrides" if source else "command-line overrides"
    return from_dict(cls, data, source=source, base=base)
