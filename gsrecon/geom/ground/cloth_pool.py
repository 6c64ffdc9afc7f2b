"""The cloth on tiles, in worker processes: the tiling, the started cloth whose result is collected later,
and the worker pool with its pipe protocol."""

from __future__ import annotations

import os
import sys

import numpy as np

from gsrecon.core.runtime import thread_env
from gsrecon.geom import raster as R
from gsrecon.geom.ground.csf import csf_ground
from gsrecon.geom.ground.lownoise import stable_argsort


def fits_one_tile(extent: np.ndarray, tile_m: float, margin_m: float) -> bool:
    """Whether a cloud of this xy ``extent`` is one tile of :func:`cloth_tiles` (a tile and its margins)."""
    return bool(max(extent) <= tile_m + 2 * margin_m)


def cloth_tiles(xy: np.ndarray, tile_m: float = 250.0, margin_m: float = 10.0) -> list | None:
    """The tiles :func:`csf_tiled` runs: (indices, core mask) per tile; None when one tile covers all."""
    lo, hi = R.bounds(xy)
    if fits_one_tile(hi - lo, tile_m, margin_m):
        return None
    # buckets of margin size, so that a tile plus its margin is a block of whole buckets
    per = max(1, int(round(tile_m / margin_m)))
    bx = ((xy[:, 0] - lo[0]) / margin_m).astype(np.int64)      # >= 0: truncation is floor
    by = ((xy[:, 1] - lo[1]) / margin_m).astype(np.int64)
    nbx, nby = int(bx.max()) + 1, int(by.max()) + 1
    key = by * nbx + bx
    order = stable_argsort(key, nbx * nby)
    start = np.searchsorted(key[order], np.arange(nbx * nby + 1))
    # the extent split into equal tiles of at most ``per`` buckets a side (not ``per`` from the corner and
    # a sliver at the far edge): tiles of one size keep the cloth workers evenly loaded
    px = -(-nbx // -(-nbx // per))
    py = -(-nby // -(-nby // per))
    tiles = []
    for ty in range(0, nby, py):
        for tx in range(0, nbx, px):
            rows = range(max(ty - 1, 0), min(ty + py + 1, nby))
            idx = np.concatenate([order[start[r * nbx + max(tx - 1, 0)]:start[r * nbx + min(tx + px + 1, nbx)]]
                                  for r in rows])
            ix, iy = bx[idx], by[idx]
            core = (ix >= tx) & (ix < tx + px) & (iy >= ty) & (iy < ty + py)
            if len(idx) >= 10 and core.any():
                tiles.append((idx, core))
    return tiles


def csf_tiled(xyz: np.ndarray, *, tile_m: float = 250.0, margin_m: float = 10.0, tiles: list | None = None,
              workers: int = 0, **csf_kw) -> np.ndarray:
    """:func:`csf_ground` on square tiles of ``tile_m`` with ``margin_m`` of overlap on each side; each
    point takes the class from the tile whose core holds it (``tiles``: :func:`cloth_tiles` of these
    points, when the caller runs the same points several times).

    The package's run time grows faster than its cloth (1 km2 at 1 m in one piece: 14 s; as 16 tiles
    of 250 m: 6 s). Tiles keep every run small; the margin keeps the cloth's free edges away from the
    cores. Each cloth runs on one OpenMP thread (:func:`one_cloth_thread`). ``workers`` 0 runs the tiles
    in this process; ``workers`` >= 1 on that many worker processes at once (the package holds the GIL).
    Both give the same classes, for any number of workers, on every machine (``tests/test_ground.py``).
    """
    return TiledCloth(xyz, tile_m=tile_m, margin_m=margin_m, tiles=tiles, workers=workers, **csf_kw).result()


class TiledCloth:
    """:func:`csf_tiled`, started: with ``workers`` >= 1 the first tiles are on their way to the worker
    processes when the constructor returns, and :meth:`result` collects the mask. In between, the
    caller's own work runs while the workers run the cloth (on two cores with one tile, the second core
    is otherwise idle). The mask is the same as :func:`csf_tiled`'s, whatever runs in between. The
    workers serve one started cloth at a time: starting another before this one's :meth:`result`
    abandons this one (its workers are restarted, and its :meth:`result` raises)."""

    def __init__(self, xyz: np.ndarray, *, tile_m: float = 250.0, margin_m: float = 10.0,
                 tiles: list | None = None, workers: int = 0, **csf_kw):
        if tiles is None:
            tiles = cloth_tiles(xyz[:, :2], tile_m, margin_m)
        self._whole = tiles is None     # one tile: the cloud itself, no copy and no margin to drop
        self._xyz, self._tiles, self._kw = xyz, tiles or [None], csf_kw
        self._workers = min(workers, len(self._tiles))
        # the largest tiles first, so that a large and a small tile seldom share a turn
        self._order = [0] if self._whole else sorted(range(len(tiles)), key=lambda i: -len(tiles[i][0]))
        self._pool = None
        self._mask = None
        if self._workers > 0:
            self._pool = _ClothWorkers.get(self._workers)
            self._pool.owner = self
            self._send(self._order[:self._workers])

    def _points(self, i: int) -> np.ndarray:
        return self._xyz if self._whole else self._xyz[self._tiles[i][0]]

    def _send(self, group: list) -> None:
        for k, i in enumerate(group):
            self._pool.send(k, self._points(i), self._kw)

    def result(self) -> np.ndarray:
        """The ground mask: each point's class from the tile whose core holds it."""
        if self._mask is not None:
            return self._mask
        tiles, n = self._tiles, self._workers
        if n <= 0:
            masks = [csf_ground(self._points(i), **self._kw) for i in range(len(tiles))]
        else:               # one tile per worker at a time
            if self._pool.owner is not self:
                raise RuntimeError("this cloth was abandoned: another cloth was started in this process "
                                   "before its result was collected (one started cloth at a time)")
            masks: list = [None] * len(tiles)
            for start in range(0, len(self._order), n):
                group = self._order[start:start + n]
                if start:
                    self._send(group)
                for k, i in enumerate(group):
                    masks[i] = self._pool.receive(k)
            self._pool.owner = None
        if self._whole:
            mask = masks[0]
        else:
            mask = np.zeros(len(self._xyz), dtype=bool)
            for (idx, core), tile_mask in zip(tiles, masks):
                mask[idx[core]] = tile_mask[core]
        self._mask = mask
        return mask


class _ClothWorkers:
    """Child processes that run :func:`csf_ground` on the tiles they are sent (``python -m
    gsrecon.geom.ground._worker``: a tile and its keyword arguments in on stdin, its ground mask out
    on stdout). Started once per process and kept (a fresh interpreter takes about 0.2 s to import us).

    Not ``multiprocessing``: spawned children re-run the user's main script, and a forked child of a process
    whose OpenMP pool runs hangs in its first parallel region with more than one thread (libgomp is not
    fork-safe, and with torch imported the package runs on torch's runtime). A fresh interpreter starts
    from a clean state whatever the parent ran."""

    _pool: "_ClothWorkers | None" = None

    def __init__(self):
        self.procs = []
        self.writers: dict = {}     # worker index -> the thread writing its tile
        self.pending: set = set()   # workers with a tile sent and its mask not read yet
        self.owner = None           # the TiledCloth whose tiles they are

    @classmethod
    def get(cls, n: int) -> "_ClothWorkers":
        if cls._pool is None:
            import atexit

            cls._pool = cls()
            atexit.register(cls._pool.close)
        pool = cls._pool
        for k in list(pool.pending):    # a tile sent and never collected (its caller failed, or started
            pool.procs[k].kill()        # another cloth first): that worker's next answer would be stale
            pool.procs[k].wait()
        for writer in pool.writers.values():    # their pipes are closed now: the writes end
            writer.join()
        pool.writers.clear()
        pool.pending.clear()
        pool.owner = None
        pool.procs = [p for p in pool.procs if p.poll() is None]
        while len(pool.procs) < n:
            pool.procs.append(pool._start())
        return pool

    @staticmethod
    def _start():
        import subprocess

        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
        env = {**os.environ, **thread_env(1),
               "PYTHONPATH": os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])}
        return subprocess.Popen([sys.executable, "-m", "gsrecon.geom.ground._worker"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)

    def send(self, k: int, pts: np.ndarray, csf_kw: dict) -> None:
        """Sends a tile to worker ``k`` and returns at once: a thread writes it (the pipe holds 64 kB, so a
        write waits for the worker to read, and a worker still starting reads nothing for 0.3 s)."""
        import json
        import threading

        head = json.dumps({"n": len(pts), "kw": csf_kw}).encode()
        data = np.ascontiguousarray(pts, dtype=np.float64)
        proc = self.procs[k]

        def write():
            try:
                proc.stdin.write(len(head).to_bytes(8, "little") + head)
                proc.stdin.write(memoryview(data).cast("B"))
                proc.stdin.flush()
            except (OSError, ValueError):
                pass            # the worker died (receive() says so) or the pool closed at exit

        self.pending.add(k)
        self.writers[k] = threading.Thread(target=write, daemon=True)
        self.writers[k].start()

    def receive(self, k: int) -> np.ndarray:
        proc = self.procs[k]
        self.writers.pop(k).join()
        n = int.from_bytes(_read_exactly(proc.stdout, 8, proc), "little")
        mask = np.frombuffer(_read_exactly(proc.stdout, n, proc), dtype=np.uint8).astype(bool)
        self.pending.discard(k)
        return mask

    def close(self) -> None:
        for proc in self.procs:
            try:
                proc.stdin.close()
                proc.wait(timeout=10)
            except Exception:      # noqa: BLE001 - at exit: a worker that will not stop is killed
                proc.kill()
        self.procs = []


def _read_exactly(stream, n: int, proc=None) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            if proc is None:
                raise EOFError
            raise RuntimeError(f"cloth worker {proc.pid} exited with {proc.wait()} (see its message above)")
        buf += chunk
    return bytes(buf)


def cloth_worker_loop() -> int:
    """The loop of a cloth worker process (:class:`_ClothWorkers`). The package prints on the C-level
    stdout, so the results go out on a copy of it and stdout itself goes to /dev/null."""
    import json

    out = os.fdopen(os.dup(1), "wb")
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    stdin = sys.stdin.buffer
    while True:
        try:
            size = int.from_bytes(_read_exactly(stdin, 8), "little")
        except EOFError:
            return 0
        head = json.loads(_read_exactly(stdin, size))
        pts = np.frombuffer(_read_exactly(stdin, 24 * head["n"]), dtype=np.float64).reshape(-1, 3)
        mask = csf_ground(pts, **head["kw"]).astype(np.uint8).tobytes()
        out.write(len(mask).to_bytes(8, "little") + mask)
        out.flush()


def start_workers(n: int) -> None:
    """Boot ``n`` cloth workers now (0.3 s each: a fresh interpreter importing numpy and the package), so
    that they are ready when the first cloth is sent."""
    _ClothWorkers.get(n)
