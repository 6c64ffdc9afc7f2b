"""Process-wide runtime settings taken from the environment (threads, logging)."""

from __future__ import annotations

import logging
import os

THREADS_ENV = "GSRECON_NUM_THREADS"


def num_threads(default: int | None = None) -> int:
    """Threads to use: ``$GSRECON_NUM_THREADS``, else ``default``, else all cores."""
    value = os.environ.get(THREADS_ENV)
    if value:
        try:
            n = int(value)
        except ValueError:
            raise ValueError(f"{THREADS_ENV} must be an integer, got {value!r}") from None
        if n < 1:
            raise ValueError(f"{THREADS_ENV} must be >= 1, got {n}")
        return n
    return default or (os.cpu_count() or 1)


THREAD_VARIABLES = (THREADS_ENV, "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def thread_env(n: int) -> dict[str, str]:
    """The environment variables that give a new process ``n`` threads: ours and those that OpenMP,
    OpenBLAS and MKL read when they load. A child must have them as it starts: numpy's and scipy's OpenBLAS
    take their thread count at import and keep it, so setting them inside the child once anything has
    imported numpy changes nothing (two workers of two BLAS threads each on two cores wait on each
    other)."""
    return {k: str(n) for k in THREAD_VARIABLES}


def configure_threads() -> int:
    """Apply :func:`num_threads` to OpenCV, OpenMP and, if it is loaded, torch.

    torch is not imported here (it is slow to import); stages that use it call
    :func:`configure_threads` again after importing it.
    """
    import sys

    n = num_threads()
    os.environ.setdefault("OMP_NUM_THREADS", str(n))
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    return n


def setup_logging(quiet: bool = False, verbose: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", force=True)


def progress(iterable=None, *, desc: str = "", total: int | None = None, unit: str = "it"):
    """A tqdm progress bar that honours ``--quiet`` (``GSRECON_QUIET=1``)."""
    from tqdm.auto import tqdm

    disable = os.environ.get("GSRECON_QUIET") == "1"
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, leave=False,
                dynamic_ncols=True)
