"""The fusion stage's mesh on a run's fused cloud: time and the mesh against the synthetic town's surface,
for each point sampling the mesher may take.

    python tools/bench_mesh.py runs/demo [--sample auto,0] [--orient scipy,open3d] [--json docs/bench/mesh_demo.json]

``--sample``: ``auto`` (the default of ``fusion.mesh.sample_m``: half the Poisson octree's finest cell), ``0``
(every point) or a cell size in metres. ``--orient``: the normals' orientation (``fusion.mesh.orient``):
``scipy`` (the default) or ``open3d`` (the reference); every sample is meshed with every orientation. Scores: area-uniform samples of the mesh (one per 5 cm²)
against ``synth/gt/surface.ply``: accuracy, completeness, F at 0.2 and 0.5 m.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a run folder with fusion/fused.ply and synth/gt/surface.ply")
    p.add_argument("--sample", default="auto,0")
    p.add_argument("--orient", default="scipy")
    p.add_argument("--json")
    args = p.parse_args(argv)
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.core.runtime import configure_threads, num_threads
    from gsrecon.eval.cloud import cloud_metrics
    from gsrecon.fusion.mesh import MeshConfig, mesh_cloud, poisson_sample, sample_mesh

    configure_threads()
    run = pathlib.Path(args.run)
    xyz = read_cloud(run / "fusion" / "fused.ply").xyz
    gt = read_cloud(run / "synth" / "gt" / "surface.ply").xyz
    rows = {}
    for spec, orient in ((s, o) for s in args.sample.split(",") for o in args.orient.split(",")):
        cfg = dataclasses.replace(MeshConfig(), sample_m=None if spec == "auto" else float(spec), orient=orient)
        spec = f"sample={spec},orient={orient}"
        t = time.perf_counter()
        m = mesh_cloud(xyz, cfg)
        seconds = time.perf_counter() - t
        s = cloud_metrics(sample_mesh(m, 0.05), gt, (0.2, 0.5))
        rows[spec] = {"seconds": round(seconds, 1), "points_meshed": int(len(poisson_sample(xyz, cfg))),
                      "triangles": int(len(m.triangles)), "accuracy_mean_m": round(s.accuracy_mean_m, 4),
                      "completeness_mean_m": round(s.completeness_mean_m, 4),
                      "fscore_0.2": round(s.fscore[0.2], 4), "fscore_0.5": round(s.fscore[0.5], 4)}
        print(spec, rows[spec], flush=True)
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "threads": num_threads(),
           "run": str(run), "fused_points": int(len(xyz)), "rows": rows}
    if args.json:
        from gsrecon.core.io.atomic import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
