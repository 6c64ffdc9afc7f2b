from __future__ import annotations

import contextlib
import json
import os
import pathlib
import tempfile

from gsrecon.core.errors import InputDataError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    The temporary name keeps the suffix so libraries that dispatch on it still work.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the final file the usual mode
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def require_file(path) -> pathlib.Path:
    """``path`` as a Path; :class:`InputDataError` naming it when it is not an existing file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputDataError(f"{path}: file not found")
    return path


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, data, indent: int | None = 1) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=indent, allow_nan=False)
            f.write("\n")


def read_json(path) -> dict:
    path = require_file(path)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputDataError(f"{path}: not valid JSON ({e})") from None
