"""Buildings modelled in worker processes and as Ray tasks give the records of the sequential run."""

import dataclasses
import os

import numpy as np
import pytest

from gsrecon.core.errors import ConfigError
from gsrecon.core.parallel import WORKER_NICE, ParallelConfig, chunks_of, map_ordered, worker_pool


def _square(x):
    return x * x


def test_map_ordered_keeps_the_order_and_checks_its_config():
    items = list(range(23))
    want = [x * x for x in items]
    assert map_ordered(_square, items) == want
    assert map_ordered(_square, items, ParallelConfig(workers=2, chunk=5)) == want
    assert map_ordered(_square, []) == []
    with pytest.raises(ConfigError, match="workers must be at least 1 or auto"):
        ParallelConfig(workers=0)
    with pytest.raises(ConfigError, match="workers must be at least 1 or auto"):
        ParallelConfig(workers="many")
    with pytest.raises(ConfigError, match="choose processes or ray"):
        ParallelConfig(executor="threads")


def test_the_costliest_items_go_first_in_small_chunks_and_come_back_in_order():
    items = [3, 40, 1, 40, 7, 2, 9, 5, 6, 8]
    order, chunks = chunks_of(items, ParallelConfig(workers=2, chunk=8), cost=lambda x: x)
    assert [items[k] for k in order] == [40, 40, 9, 8, 7, 6, 5, 3, 2, 1] and order[:2] == [1, 3]   # ties in order
    assert [len(c) for c in chunks] == [1] * 10          # 10 items, 2 workers: a quarter of a share is under 1
    assert chunks_of(list(range(100)), ParallelConfig(workers=2, chunk=8), cost=lambda x: 1)[1][0] == list(range(8))
    assert chunks_of(items, ParallelConfig(workers=2, chunk=3))[1][0] == [3, 40, 1]       # no cost: as given
    want = [x * x for x in items]
    assert map_ordered(_square, items, ParallelConfig(workers=2, chunk=8), cost=lambda x: x) == want


def _niceness(_):
    import os

    return os.nice(0)


def _imported(name):
    import sys

    return name in sys.modules


def test_a_pool_started_ahead_has_its_modules_imported_and_gives_the_same_results(monkeypatch):
    monkeypatch.setenv("GSRECON_NUM_THREADS", "2")
    cfg = ParallelConfig(workers="auto", chunk=1)
    assert cfg.resolved().workers == 2 and ParallelConfig(workers=3).resolved().workers == 3
    items = list(range(7))
    with worker_pool(cfg, ("colorsys",)) as pool:
        assert pool is not None
        assert map_ordered(_square, items, cfg, pool=pool) == [x * x for x in items]
        assert map_ordered(_imported, ["colorsys"] * 4, cfg, pool=pool) == [True] * 4   # imported as they started
    with worker_pool(cfg) as pool:
        assert map_ordered(_imported, ["colorsys"] * 4, cfg, pool=pool) == [False] * 4
        if hasattr(os, "nice"):        # below the parent: their start-up takes only what it leaves
            assert map_ordered(_niceness, [0, 1], cfg, pool=pool) == [min(19, os.nice(0) + WORKER_NICE)] * 2
    with worker_pool(ParallelConfig(workers=1)) as pool:          # in this process: no pool
        assert pool is None
    with worker_pool(ParallelConfig(workers=2, executor="ray")) as pool:
        assert pool is None
    assert map_ordered(_square, [1, 2, 3], ParallelConfig(workers=2, chunk=8)) == [1, 4, 9]   # one chunk, here


def test_auto_workers_follow_the_clouds_size(monkeypatch):
    from gsrecon.geom.buildings import AUTO_POINTS_PER_WORKER, BuildingsConfig, modelling_workers

    monkeypatch.setenv("GSRECON_NUM_THREADS", "4")
    auto = BuildingsConfig().parallel
    assert auto.workers == "auto"
    assert modelling_workers(auto, 20_000).workers == 1            # a small cloud: modelled in this process
    assert modelling_workers(auto, 2 * AUTO_POINTS_PER_WORKER).workers == 2
    assert modelling_workers(auto, 10 ** 7).workers == 4           # at most one per thread
    assert modelling_workers(ParallelConfig(workers=3), 10).workers == 3   # a count is kept


def _worker_env(_):
    import os

    return os.environ.get("GSRECON_NUM_THREADS"), os.environ.get("GSRECON_QUIET")


def test_worker_processes_split_the_threads_and_draw_no_bars_of_their_own(monkeypatch):
    monkeypatch.setenv("GSRECON_NUM_THREADS", "4")
    monkeypatch.delenv("GSRECON_QUIET", raising=False)
    assert map_ordered(_worker_env, [0, 1], ParallelConfig(workers=2, chunk=1)) == [("2", "1")] * 2
    assert map_ordered(_worker_env, [0]) == [("4", None)]      # in this process: as it was


def test_a_worker_s_blas_has_its_share_of_the_threads_from_its_start(tmp_path):
    # OpenBLAS reads its thread count once, as numpy loads, and a spawned worker loads the parent's main
    # module (here, as in ``python -m gsrecon``, one that imports numpy) before anything of ours runs in it:
    # a worker given its share only then kept the parent's count, and two workers on two cores ran 30-40 %
    # slower for it
    import subprocess
    import sys

    script = tmp_path / "blas.py"
    script.write_text(
        "import os\nimport numpy\nfrom gsrecon.core.parallel import ParallelConfig, map_ordered, worker_pool\n"
        "def blas(_):\n"
        "    from threadpoolctl import threadpool_info\n"
        "    return sorted({d['num_threads'] for d in threadpool_info() if d['user_api'] == 'blas'})\n"
        "if __name__ == '__main__':\n"
        "    cfg = ParallelConfig(workers=2, chunk=1)\n"
        "    with worker_pool(cfg, ('scipy.linalg',)) as pool:\n"
        "        print(map_ordered(blas, [0, 1], cfg, pool=pool), os.environ['OPENBLAS_NUM_THREADS'])\n")
    env = {**os.environ, "GSRECON_NUM_THREADS": "2", "OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2"}
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    # each worker one thread (of the two), the parent's environment as it was
    assert run.stdout.split() == ["[[1],", "[1]]", "2"]


def _signature(res):
    out = []
    for r in res.records:
        v = None if r.solid is None else np.round(np.asarray(r.solid.vertices), 9)
        out.append((r.id, r.status, r.n_points,
                    None if v is None else v.tobytes(), None if r.solid is None else r.solid.faces,
                    r.rmse_m, r.coverage))
    return out


@pytest.mark.parametrize("executor", ["processes", "ray"])
def test_parallel_buildings_equal_the_sequential_run(town, executor):
    from gsrecon.core.io.clouds import read_las
    from gsrecon.geom.buildings import BuildingsConfig, reconstruct
    from gsrecon.geom.ground import ground_filter

    als = read_las(town(5, oblique_count=0, supersample=1, tls_angular_step_deg=3) / "lidar" / "als.las")
    ground = ground_filter(als.xyz)
    cfg = BuildingsConfig(classes="ignore")
    seq = reconstruct(als.xyz, ground, cfg, number_of_returns=als.fields.get("number_of_returns"))
    assert len(seq.models) >= 3
    par_cfg = dataclasses.replace(cfg, parallel=ParallelConfig(workers=2, executor=executor, chunk=2))
    par = reconstruct(als.xyz, ground, par_cfg, number_of_returns=als.fields.get("number_of_returns"))
    assert _signature(par) == _signature(seq)


def test_workers_started_from_an_unguarded_script_end_in_a_clear_error(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text("import math\nfrom gsrecon.core.parallel import ParallelConfig, map_ordered\n"
                      "print(map_ordered(math.sqrt, [1.0, 4.0, 9.0], ParallelConfig(workers=2, chunk=1)))\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    assert 'WorkerError: a worker process ended before its work was done' in run.stderr
    assert 'if __name__ == "__main__":' in run.stderr and "parallel.workers=1" in run.stderr


def test_the_cli_starts_its_auto_workers_ahead_and_writes_what_one_process_writes(town, tmp_path, monkeypatch):
    """``gsrecon buildings`` with the default ``parallel.workers: auto`` on a cloud big enough for two workers
    (the bound lowered for the tiny town) starts them before the ground filter and writes the files of the
    run in one process."""
    import json

    import gsrecon.core.parallel as par
    import gsrecon.geom.buildings as gb
    from gsrecon.cli import main

    monkeypatch.setenv("GSRECON_NUM_THREADS", "2")
    las = town(5, oblique_count=0, supersample=1, tls_angular_step_deg=3) / "lidar" / "als.las"
    assert main(["buildings", str(las), "--out", str(tmp_path / "one"), "-q", "--set", "parallel.workers=1"]) == 0
    started = []
    real_pool = par.worker_pool

    def watched(cfg, modules=()):
        started.append(cfg.workers)
        return real_pool(cfg, modules)

    monkeypatch.setattr(gb, "AUTO_POINTS_PER_WORKER", 1000)
    monkeypatch.setattr("gsrecon.pipeline.runs.clouds.worker_pool", watched)
    monkeypatch.setattr(gb, "worker_pool", watched)
    assert main(["buildings", str(las), "--out", str(tmp_path / "auto"), "-q"]) == 0
    assert started == [2]                     # the CLI's pool, handed to reconstruct, which starts none
    for name in ("buildings.city.json", "planes.json", "footprints.geojson"):
        assert (tmp_path / "auto" / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name
    one, auto = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("one", "auto"))
    assert auto["records"] == one["records"]
