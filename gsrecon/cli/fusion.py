"""Terrestrial and UAV clouds together: ``register``, ``fuse``, ``mesh``, ``precision`` and ``distances``."""

from __future__ import annotations

import pathlib
import time

import numpy as np

from gsrecon.cli.common import command, command_config, print_config, table
from gsrecon.core.config import to_dict
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json, write_text
from gsrecon.core.io.atomic import atomic_path
from gsrecon.core.io.clouds import read_cloud, write_cloud
from gsrecon.core.stats import distance_stats
from gsrecon.eval.cloud import cloud_to_mesh, distances
from gsrecon.fusion import (
    FuseConfig,
    MeshConfig,
    RegisterConfig,
    fuse,
    mesh_cloud,
    read_pairs,
    register as register_clouds,
)
from gsrecon.fusion.precision import precision_table, read_measurements, read_named_points


def cmd_register(args) -> int:
    cfg = command_config(RegisterConfig, args, "register")
    print_config("register", cfg)
    src, tgt = read_cloud(args.source), read_cloud(args.target)
    pairs = read_pairs(args.pairs) if args.pairs else None
    t0 = time.perf_counter()
    reg = register_clouds(src.xyz, tgt.xyz, cfg, pairs=pairs)
    out = pathlib.Path(args.out)
    write_json(out / "transform.json", {**reg.to_json(), "source": str(args.source), "target": str(args.target),
                                        "config": to_dict(cfg)})
    src.xyz = reg.transform.apply(src.xyz)
    src.crs = tgt.crs            # registered: the source now lies in the target's frame
    write_cloud(out / ("registered" + pathlib.Path(args.source).suffix.lower()), src)
    a, b, g = reg.transform.angles_deg()
    print(f"scale {reg.transform.scale:.6f}  angles (deg) alpha {a:.4f} beta {b:.4f} gamma {g:.4f}  "
          f"translation {np.round(reg.transform.t, 4).tolist()}")
    print(table([{"stage": "coarse (" + reg.coarse_method + ")", "rmse_m": reg.coarse.rmse,
                   "fitness": reg.coarse.fitness},
                  {"stage": f"fine (ICP, {reg.iterations} it)", "rmse_m": reg.fine.rmse, "fitness": reg.fine.fitness}],
                 ["stage", "rmse_m", "fitness"]))
    if reg.pair_residuals:
        print(table([{"pair": n, "error_m": e, "after_icp_m": f} for n, e, f in
                      zip(reg.pair_residuals["names"], reg.pair_residuals["error_m"],
                          reg.pair_residuals["after_icp_error_m"])], ["pair", "error_m", "after_icp_m"]))
    print(f"registered in {time.perf_counter() - t0:.1f} s -> {out}")
    return 0


def cmd_fuse(args) -> int:
    cfg = command_config(FuseConfig, args, "fuse")
    print_config("fuse", cfg)
    res = fuse([read_cloud(p) for p in args.clouds], cfg)
    write_cloud(args.out, res.cloud)
    print(table([{"source": str(p), "input": n, "kept": k} for p, n, k in
                  zip(args.clouds, res.input_per_source, res.kept_per_source)], ["source", "input", "kept"]))
    print(f"fused cloud: {len(res.cloud)} points -> {args.out}")
    return 0


def cmd_mesh(args) -> int:
    cfg = command_config(MeshConfig, args, "mesh")
    print_config("mesh", cfg)
    out = pathlib.Path(args.out)
    if out.suffix.lower() not in (".ply", ".obj", ".stl"):
        raise InputDataError(f"{out}: mesh format must be .ply, .obj or .stl")
    cloud = read_cloud(args.cloud)
    m = mesh_cloud(cloud.xyz, cfg, cloud.fields.get("normals"))
    with atomic_path(out) as tmp:
        m.to_trimesh().export(str(tmp), file_type=out.suffix.lower()[1:])
    print(f"mesh: {len(m.vertices)} vertices, {len(m.triangles)} triangles -> {out}")
    return 0


def cmd_precision(args) -> int:
    table = precision_table(read_named_points(args.model), read_measurements(args.measured))
    print(table.to_markdown())
    if args.out:
        write_text(pathlib.Path(args.out).with_suffix(".csv"), table.to_csv())
        write_text(pathlib.Path(args.out).with_suffix(".md"), table.to_markdown())
    return 0


def cmd_distances(args) -> int:
    """Cloud-to-cloud or cloud-to-mesh distances (mean, RMSE, 95th percentile)."""
    a = read_cloud(args.a)
    ref = pathlib.Path(args.b)
    if ref.suffix.lower() in (".obj", ".stl", ".off") or (ref.suffix.lower() == ".ply" and _has_faces(ref)):
        import trimesh

        try:
            m = trimesh.load(str(ref), force="mesh")
        except Exception as e:
            raise InputDataError(f"{ref}: not a readable mesh ({e})") from None
        d = cloud_to_mesh(a.xyz, m.vertices, m.faces)
        kind = "cloud-to-mesh"
    else:
        d = distances(a.xyz, read_cloud(ref).xyz)
        kind = "cloud-to-cloud"
    stats = distance_stats(d)
    print(f"{kind} {args.a} -> {args.b}: mean {stats['mean_m']:.4f} m, RMSE {stats['rmse_m']:.4f} m, "
          f"p95 {stats['p95_m']:.4f} m over {stats['n']} points")
    return 0


def _has_faces(path: pathlib.Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096)
    return b"element face" in head and b"element face 0" not in head




def register(sub) -> None:
    rg = command(sub, "register", cmd_register)
    rg.add_argument("--source", required=True)
    rg.add_argument("--target", required=True)
    rg.add_argument("--pairs", help="CSV name,xs,ys,zs,xt,yt,zt of homonymous points")
    rg.add_argument("--out", required=True, help="folder for transform.json and the registered cloud")

    fu = command(sub, "fuse", cmd_fuse)
    fu.add_argument("clouds", nargs="+")
    fu.add_argument("--out", required=True)

    me = command(sub, "mesh", cmd_mesh)
    me.add_argument("cloud")
    me.add_argument("--out", required=True, help=".ply, .obj or .stl")

    pr = command(sub, "precision", cmd_precision, config=False)
    pr.add_argument("--model", required=True, help="CSV name,x,y,z of points picked on the model")
    pr.add_argument("--measured", required=True, help="CSV from,to,measured_m of field distances")
    pr.add_argument("--out", help="write OUT.csv and OUT.md")

    di = command(sub, "distances", cmd_distances, config=False)
    di.add_argument("a", help="cloud")
    di.add_argument("b", help="reference cloud, or mesh (.obj/.stl/.ply with faces)")
