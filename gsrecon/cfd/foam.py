"""OpenFOAM as programs: dictionaries written from Python values, and the programs run with their logs.

OpenFOAM is GPL and called only as programs (Debian's ``openfoam``: v1912 of the openfoam.com fork). Its
packaged ``etc/bashrc`` cannot be sourced (it lacks ``bin/foamCleanPath``); ``WM_PROJECT_DIR`` is all the
programs need. MPI runs as root need OpenMPI's two ``ALLOW_RUN_AS_ROOT`` variables.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import shutil
import subprocess
import time

from gsrecon.core.errors import GsreconError, InputDataError

INSTALL = "apt-get install -y openfoam"
PROJECT_DIRS = ("/usr/share/openfoam", "/usr/lib/openfoam/openfoam")


class OpenFoamError(GsreconError):
    """An OpenFOAM program failed; the message names the program, the case and the log's last lines."""


class Raw(str):
    """Text written into a dictionary as it is (an expression, a ``#include``, a keyword value)."""


def fmt(value, indent: int = 0) -> str:
    """``value`` in OpenFOAM's dictionary syntax: dicts as ``{ key value; }``, lists and tuples as
    ``( ... )``, booleans as ``true``/``false``, numbers with up to 9 significant digits."""
    pad = "    " * indent
    if isinstance(value, dict):
        lines = ["{"]
        for k, v in value.items():
            lines.append(_entry(k, v, indent + 1))
        lines.append(pad + "}")
        return "\n".join(lines)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return f"{value:.9g}"
    if isinstance(value, (list, tuple)):
        if any(isinstance(v, (dict, list, tuple)) for v in value) and not all(
                isinstance(v, (int, float)) for v in value):
            inner = "\n".join("    " * (indent + 1) + fmt(v, indent + 1) for v in value)
            return f"(\n{inner}\n{pad})"
        return "(" + " ".join(fmt(v, indent) for v in value) + ")"
    return str(value)


def _entry(key: str, value, indent: int) -> str:
    pad = "    " * indent
    if isinstance(value, Raw) and key.startswith("#"):
        return f"{pad}{key} {value}"
    if isinstance(value, dict):
        return f"{pad}{key}\n{pad}{fmt(value, indent)}"
    if isinstance(value, (list, tuple)) and any(isinstance(v, dict) for v in value):
        return f"{pad}{key}\n{pad}{fmt(value, indent)};"
    return f"{pad}{key:<15} {fmt(value, indent)};"


def write_dict(path, body: dict, *, cls: str = "dictionary", location: str | None = None, obj: str | None = None) -> None:
    """Write ``body`` as the OpenFOAM dictionary file ``path`` (its ``FoamFile`` header first)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"version": 2.0, "format": "ascii", "class": cls, "object": obj or path.name}
    if location:
        header["location"] = f'"{location}"'
    text = ["// written by gsrecon", "FoamFile", fmt(header), ""]
    text += [_entry(k, v, 0) for k, v in body.items()]
    path.write_text("\n".join(text) + "\n")


def project_dir() -> str:
    """``WM_PROJECT_DIR`` of the installed OpenFOAM (the environment's, else the Debian path)."""
    env = os.environ.get("WM_PROJECT_DIR")
    if env and pathlib.Path(env).is_dir():
        return env
    for d in PROJECT_DIRS:
        if pathlib.Path(d, "etc").is_dir():
            return d
    return PROJECT_DIRS[0]


def require(program: str = "simpleFoam") -> str:
    """The path of an OpenFOAM ``program``; a clear error with the install command when it is missing."""
    path = shutil.which(program)
    if path is None:
        raise InputDataError(f"OpenFOAM's {program} is not installed (the cfd stage calls OpenFOAM v1912 as "
                             f"programs): install it with `{INSTALL}` (Debian), or `make install`")
    return path


def foam_env(n_threads: int = 1) -> dict:
    env = dict(os.environ)
    env["WM_PROJECT_DIR"] = project_dir()
    env.setdefault("OMPI_ALLOW_RUN_AS_ROOT", "1")
    env.setdefault("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
    env["OMP_NUM_THREADS"] = str(n_threads)
    env.pop("FOAM_SIGFPE", None)
    return env


@dataclasses.dataclass
class ProgramRun:
    program: str
    seconds: float
    log: pathlib.Path


def run_program(case, program: str, *args: str, np: int = 1, log_name: str | None = None,
                on_line=None, timeout_s: float | None = None) -> ProgramRun:
    """Run OpenFOAM's ``program`` on ``case`` (under ``mpirun -np np`` with ``-parallel`` when np > 1),
    writing its output to ``case/log.NAME``; ``on_line(line)`` sees every line as it comes. A non-zero exit
    is an :class:`OpenFoamError` with the log's last lines."""
    case = pathlib.Path(case).resolve()        # the program runs in the case folder
    require(program)
    cmd = [program, "-case", str(case), *args]
    if np > 1:
        cmd = [require("mpirun"), "--oversubscribe", "-np", str(np), *cmd, "-parallel"]
    log = case / f"log.{log_name or program}"
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=foam_env(), cwd=case)
        try:
            for line in proc.stdout:
                fh.write(line)
                if on_line is not None:
                    on_line(line)
            rc = proc.wait(timeout=timeout_s)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
    if rc != 0:
        raise OpenFoamError(f"{program} failed on {case} (exit {rc}); the end of {log}:\n{tail(log)}")
    return ProgramRun(program, round(time.perf_counter() - t0, 2), log)


def tail(path, n: int = 15) -> str:
    lines = pathlib.Path(path).read_text(errors="replace").splitlines()
    fatal = [i for i, s in enumerate(lines) if "FOAM FATAL" in s]
    if fatal:                      # the error block, not the stack trace after it
        i = fatal[-1]
        return "\n".join(lines[max(0, i - 2):i + n])
    return "\n".join(lines[-n:])


RESIDUAL = re.compile(r"Solving for (\w+), Initial residual = ([0-9.eE+-]+)")
TIME = re.compile(r"^Time = ([0-9.eE+-]+)\s*$")


def parse_residuals(lines) -> list[dict]:
    """Per iteration of a simpleFoam log: ``{"time": t, field: first initial residual, ...}``."""
    rows: list[dict] = []
    for line in lines:
        m = TIME.match(line.strip())
        if m:
            rows.append({"time": float(m.group(1))})
            continue
        m = RESIDUAL.search(line)
        if m and rows and m.group(1) not in rows[-1]:
            rows[-1][m.group(1)] = float(m.group(2))
    return rows
