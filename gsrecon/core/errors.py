"""The error hierarchy of gsrecon.

Every error a user can cause derives from :class:`GsreconError`; the CLI turns these
into a one-line message and exit status 2 instead of a traceback.
"""


class GsreconError(Exception):
    """Base class of errors caused by input, configuration or environment."""


class ConfigError(GsreconError):
    """A configuration file or override is wrong (unknown key, wrong type, bad value)."""


class ShapeError(GsreconError, ValueError):
    """An array has the wrong shape; the message says name, expected and got."""


class InputDataError(GsreconError, ValueError):
    """An input file or array is unusable; the message names the file and the problem."""


class WorkerError(GsreconError, RuntimeError):
    """Worker processes ended before their work was done (out of memory, or an unguarded script)."""


def check_shape(name: str, array, expected: tuple) -> None:
    """Raise :class:`ShapeError` unless ``array.shape`` matches ``expected``.

    ``expected`` holds ints or ``None`` (any size), e.g. ``(None, 3)`` for ``[N, 3]``.
    """
    shape = tuple(getattr(array, "shape", ()))
    ok = len(shape) == len(expected) and all(e is None or e == s for e, s in zip(expected, shape))
    if not ok:
        want = "[" + ", ".join("N" if e is None else str(e) for e in expected) + "]"
        raise ShapeError(f"{name} must be {want}, got {list(shape)}")


def check_cloud(name: str, xyz, min_points: int, purpose: str):
    """``xyz`` as float64 [N, 3] with at least ``min_points`` finite points, else :class:`InputDataError`."""
    import numpy as np

    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputDataError(f"{name} cloud must be [N, 3], got {list(xyz.shape)}")
    if len(xyz) < min_points:
        raise InputDataError(f"{name} cloud has {len(xyz)} points; {purpose} needs at least {min_points}")
    if not np.isfinite(xyz).all():
        raise InputDataError(f"{name} cloud contains NaN or inf coordinates")
    return xyz
