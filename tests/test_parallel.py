"""Buildings modelled in worker processes and as Ray tasks give the records of the sequential run."""

import dataclasses

import numpy as np
import pytest

from gsrecon.core.errors import ConfigError
from gsrecon.core.parallel import ParallelConfig, chunks_of, map_ordered


def _square(x):
    return x * x


def test_map_ordered_keeps_the_order_and_checks_its_config():
    items = list(range(23))
    want = [x * x for x in items]
    assert map_ordered(_square, items) == want
    assert map_ordered(_square, items, ParallelConfig(workers=2, chunk=5)) == want
    assert map_ordered(_square, []) == []
    with pytest.raises(ConfigError, match="workers must be at least 1"):
        ParallelConfig(workers=0)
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


def _worker_env(_):
    import os

    return os.environ.get("GSRECON_NUM_THREADS"), os.environ.get("GSRECON_QUIET")


def test_worker_processes_split_the_threads_and_draw_no_bars_of_their_own(monkeypatch):
    monkeypatch.setenv("GSRECON_NUM_THREADS", "4")
    monkeypatch.delenv("GSRECON_QUIET", raising=False)
    assert map_ordered(_worker_env, [0, 1], ParallelConfig(workers=2, chunk=1)) == [("2", "1")] * 2
    assert map_ordered(_worker_env, [0]) == [("4", None)]      # in this process: as it was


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
