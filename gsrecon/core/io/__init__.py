"""File I/O. Every writer goes through :func:`atomic_path`: data is written to a temporary
file beside the target and renamed into place, so a killed run never leaves a
half-written artefact under the final name."""

from gsrecon.core.io.atomic import atomic_path, read_json, write_json, write_text

__all__ = ["atomic_path", "read_json", "write_json", "write_text"]
