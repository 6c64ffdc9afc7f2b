"""Independent work items run in order, in this process, in worker processes, or as Ray tasks: one code path.

:func:`map_ordered` returns ``[fn(item) for item in items]`` whatever the executor, so a parallel run gives
the outputs of the sequential one. ``fn`` must be a module-level function and the items picklable. Worker
processes are spawned (never forked: a parent that loaded torch or OpenMP must not be copied) and each
gets ``GSRECON_NUM_THREADS / workers`` threads and no progress bars of its own (``GSRECON_QUIET``: the
parent's bar counts the chunks), at a lower priority than the parent (:data:`WORKER_NICE`).
:func:`worker_pool` starts the processes ahead of the work, so that their start-up (spawn, imports)
overlaps with what the caller does meanwhile, on the CPU time it leaves. Ray joins ``ray_address`` (a
cluster) or starts a local instance, which it shuts down afterwards.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Callable, Literal

from gsrecon.core.errors import ConfigError, WorkerError
from gsrecon.core.runtime import num_threads, progress, thread_env


@dataclasses.dataclass(frozen=True)
class ParallelConfig:
    workers: int | Literal["auto"] = 1                 # 1: in this process; auto: one per GSRECON_NUM_THREADS
    executor: Literal["processes", "ray"] = "processes"
    ray_address: str | None = None                     # None: a local Ray instance; "auto" or "ray://host:port"
    chunk: int = 8                                     # items per task

    def __post_init__(self):
        if self.workers != "auto" and not (isinstance(self.workers, int) and self.workers >= 1):
            raise ConfigError(f"parallel.workers must be at least 1 or auto, got {self.workers!r}")
        if self.executor not in ("processes", "ray"):
            raise ConfigError(f"parallel.executor {self.executor!r}: choose processes or ray")
        if self.chunk < 1:
            raise ConfigError(f"parallel.chunk must be at least 1, got {self.chunk}")

    def resolved(self) -> "ParallelConfig":
        """This config with ``workers`` a count: ``auto`` is the thread count (:func:`num_threads`)."""
        return dataclasses.replace(self, workers=num_threads()) if self.workers == "auto" else self


BROKEN_POOL = ("a worker process ended before its work was done: it ran out of memory, or it was started from "
               "a Python script whose top level is not guarded by `if __name__ == \"__main__\":` (worker "
               "processes import that script again); guard the script, or set parallel.workers=1")


WORKER_NICE = 10     # a worker's priority below its parent's (Unix): its start-up takes only what the parent leaves


def _init_worker(modules: tuple[str, ...] = ()) -> None:
    if hasattr(os, "nice"):
        os.nice(WORKER_NICE)
    os.environ["GSRECON_QUIET"] = "1"
    import importlib

    for m in modules:            # imported while the parent still prepares the work
        importlib.import_module(m)


@contextlib.contextmanager
def _environment(values: dict[str, str]):
    """``os.environ`` with ``values`` set while inside, as it was again on leaving."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _nothing() -> None:
    return None


@contextlib.contextmanager
def worker_pool(cfg: ParallelConfig, modules: tuple[str, ...] = ()):
    """Worker processes started now, each importing ``modules``, for :func:`map_ordered` (``pool``) to use
    later: a pool of ``cfg.workers`` spawned processes, or None where ``cfg`` runs in this process or on Ray.
    Their start-up costs about as much as the modules' imports (0.5-1 s each); started while the caller
    prepares its items, it runs beside that work instead of after it. Shut down on leaving."""
    cfg = cfg.resolved()
    if cfg.executor != "processes" or cfg.workers == 1:
        yield None
        return
    import concurrent.futures
    import multiprocessing

    threads = max(1, num_threads() // cfg.workers)
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=cfg.workers,
                                                  mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_init_worker, initargs=(tuple(modules),))
    try:
        with _environment(thread_env(threads)):   # a spawned child's environment is the parent's at spawn
            for _ in range(cfg.workers):          # a pending task each: every worker is spawned now
                pool.submit(_nothing)
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_chunk(fn: Callable, chunk: list) -> list:
    return [fn(x) for x in chunk]


def map_ordered(fn: Callable, items: list, cfg: ParallelConfig = ParallelConfig(), *, desc: str = "",
                unit: str = "it", cost: Callable | None = None, pool=None) -> list:
    """``[fn(x) for x in items]``, run as ``cfg`` says (module docstring); with ``desc``, a progress bar
    (per item in this process, per chunk in workers). ``cost`` (an item's expected cost, a number) makes
    the workers take the costliest items first, in chunks small enough (:func:`chunks_of`) that one large
    item does not leave a worker waiting on another; the results keep the order of ``items``. ``pool``: the
    processes of :func:`worker_pool` for ``cfg``, already started (None: started here, and shut down)."""
    items = list(items)
    cfg = cfg.resolved()
    if not items:
        return []
    if cfg.executor == "processes" and (cfg.workers == 1 or len(items) == 1):
        return [fn(x) for x in (progress(items, desc=desc, unit=unit) if desc else items)]
    order, chunks = chunks_of(items, cfg, cost)
    if cfg.executor == "processes":
        import concurrent.futures.process
        import functools

        n = min(cfg.workers, len(chunks))
        if pool is None and n == 1:        # one chunk: no process to start for it
            parts = [_run_chunk(fn, c) for c in (progress(chunks, desc=desc, unit=unit) if desc else chunks)]
        else:
            with contextlib.nullcontext(pool) if pool is not None else \
                    worker_pool(dataclasses.replace(cfg, workers=n)) as workers:
                done = workers.map(functools.partial(_run_chunk, fn), chunks)
                try:
                    parts = list(progress(done, desc=desc, total=len(chunks), unit=unit) if desc else done)
                except concurrent.futures.process.BrokenProcessPool:
                    raise WorkerError(BROKEN_POOL) from None
    else:
        parts = _ray_map(fn, chunks, cfg)
    out = [None] * len(items)
    for k, r in zip(order, (r for part in parts for r in part)):
        out[k] = r
    return out


def chunks_of(items: list, cfg: ParallelConfig, cost: Callable | None = None) -> tuple[list[int], list[list]]:
    """The chunks of ``items`` the workers take in turn, and the item index of each of their entries in
    order: ``cfg.chunk`` items each, in order; with ``cost``, the costliest first (ties in order), and at
    most a quarter of an even share per chunk, so that the last chunks are small."""
    cfg = cfg.resolved()
    order = list(range(len(items)))
    size = cfg.chunk
    if cost is not None:
        costs = [float(cost(x)) for x in items]
        order.sort(key=lambda k: -costs[k])
        size = max(1, min(cfg.chunk, len(items) // (4 * cfg.workers)))
    ranked = [items[k] for k in order]
    return order, [ranked[i:i + size] for i in range(0, len(ranked), size)]


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int):
    """Ray, joined at ``address`` (a cluster) or started here with ``num_cpus`` (and shut down after); an
    instance already running is used as it is."""
    import ray

    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus, **kwargs)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _ray_map(fn: Callable, chunks: list, cfg: ParallelConfig) -> list:
    with ray_session(cfg.ray_address, cfg.workers) as ray:
        task = ray.remote(num_cpus=1)(_run_chunk)
        return ray.get([task.remote(fn, c) for c in chunks])
