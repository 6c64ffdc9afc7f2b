"""The ``gsrecon`` command: one subcommand per stage, ``run`` chains them.

Every subcommand prints its resolved config at the start and a timing table at the end;
errors a user can cause end with a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import pathlib
import sys
import time

import numpy as np

from gsrecon import __version__
from gsrecon.core.errors import ConfigError, GsreconError, InputDataError
from gsrecon.synth.config import PRESETS

log = logging.getLogger("gsrecon")


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML config (the stage's section, or plain keys)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="only warnings and errors, no progress bars")
    p.add_argument("--verbose", "-v", action="store_true", help="debug logging")


def _command(sub, name: str, func, help: str, *, config: bool = True) -> argparse.ArgumentParser:
    """A subcommand with the shared options (``--config``/``--set`` when it has a config, ``-q``/``-v``)."""
    p = sub.add_parser(name, help=help)
    if config:
        _add_config(p)
    _add_common(p)
    p.set_defaults(func=func)
    return p


def _print_config(title: str, cfg) -> None:
    from gsrecon.core.config import to_dict

    import yaml

    log.info("%s config:\n%s", title, yaml.safe_dump(to_dict(cfg), sort_keys=False).rstrip())


def _table(rows: list[dict], cols: list[str]) -> str:
    cells = [[("" if r.get(c) is None else (f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r[c])))
              for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(out)


def cmd_synth(args) -> int:
    from gsrecon.core.config import from_dict, merge, parse_overrides, read_yaml
    from gsrecon.synth import SynthConfig, preset, synthesize

    data = read_yaml(args.config) if args.config else {}
    data = dict(data.get("synth", data)) if isinstance(data, dict) else data
    name = args.preset or data.pop("preset", None) or "demo"
    data.pop("preset", None)
    if args.seed is not None:
        data["seed"] = args.seed
    data = merge(data, parse_overrides(args.set))
    cfg = from_dict(SynthConfig, data, source=args.config or "command line", base=preset(name))
    _print_config("synth", cfg)
    out = pathlib.Path(args.out)
    res = synthesize(cfg, out)
    rows = [{"step": k, "seconds": v} for k, v in res.timings_s.items()]
    print(_table(rows, ["step", "seconds"]))
    print(f"synthetic town ({cfg.preset}, seed {cfg.seed}): {res.n_images} images, {res.n_buildings} buildings, "
          f"{res.n_trees} trees, {res.n_als_points} ALS points, {res.n_tls_points} TLS points -> {out}")
    return 0


def cmd_validate(args) -> int:
    from gsrecon.core.io.cityjson import validate_cityjson

    problems = validate_cityjson(args.file, check_geometry=not args.schema_only)
    if problems:
        for p in problems:
            print(f"{args.file}: {p}")
        return 1
    print(f"{args.file}: valid (schema{'' if args.schema_only else ', references, watertight solids'})")
    return 0


def cmd_run(args) -> int:
    from gsrecon.core.config import parse_overrides
    from gsrecon.pipeline import load_run_config, run

    cfg = load_run_config(args.config, parse_overrides(args.set))
    _print_config("run", cfg)
    t0 = time.perf_counter()
    rows = run(cfg, args.out)
    print(_table(rows, ["stage", "status", "seconds", "what"]))
    print(f"results in {pathlib.Path(args.out).resolve()}  ({time.perf_counter() - t0:.0f} s)")
    failed = [r for r in rows if str(r.get("status", "")).startswith(("FAILED", "failed"))]
    return 1 if failed else 0


def _stage_config(cls, args, section: str, base=None):
    """A stage's config: ``base`` (or the defaults), its section of --config (or the whole
    file), then --set overrides."""
    from gsrecon.core.config import load_config, read_yaml

    path = getattr(args, "config", None)
    use_section = None
    if path:
        data = read_yaml(path)
        use_section = section if isinstance(data, dict) and section in data else None
    return load_config(cls, path, getattr(args, "set", None), section=use_section, base=base)


def cmd_register(args) -> int:
    from gsrecon.core.config import to_dict
    from gsrecon.core.io import write_json
    from gsrecon.core.io.clouds import read_cloud, write_cloud
    from gsrecon.fusion import RegisterConfig, read_pairs, register

    cfg = _stage_config(RegisterConfig, args, "register")
    _print_config("register", cfg)
    src, tgt = read_cloud(args.source), read_cloud(args.target)
    pairs = read_pairs(args.pairs) if args.pairs else None
    t0 = time.perf_counter()
    reg = register(src.xyz, tgt.xyz, cfg, pairs=pairs)
    out = pathlib.Path(args.out)
    write_json(out / "transform.json", {**reg.to_json(), "source": str(args.source), "target": str(args.target),
                                        "config": to_dict(cfg)})
    src.xyz = reg.transform.apply(src.xyz)
    write_cloud(out / ("registered" + pathlib.Path(args.source).suffix.lower()), src)
    a, b, g = reg.transform.angles_deg()
    print(f"scale {reg.transform.scale:.6f}  angles (deg) alpha {a:.4f} beta {b:.4f} gamma {g:.4f}  "
          f"translation {np.round(reg.transform.t, 4).tolist()}")
    print(_table([{"stage": "coarse (" + reg.coarse_method + ")", "rmse_m": reg.coarse.rmse,
                   "fitness": reg.coarse.fitness},
                  {"stage": f"fine (ICP, {reg.iterations} it)", "rmse_m": reg.fine.rmse, "fitness": reg.fine.fitness}],
                 ["stage", "rmse_m", "fitness"]))
    if reg.pair_residuals:
        print(_table([{"pair": n, "error_m": e, "after_icp_m": f} for n, e, f in
                      zip(reg.pair_residuals["names"], reg.pair_residuals["error_m"],
                          reg.pair_residuals["after_icp_error_m"])], ["pair", "error_m", "after_icp_m"]))
    print(f"registered in {time.perf_counter() - t0:.1f} s -> {out}")
    return 0


def cmd_fuse(args) -> int:
    from gsrecon.core.io.clouds import read_cloud, write_cloud
    from gsrecon.fusion import FuseConfig, fuse

    cfg = _stage_config(FuseConfig, args, "fuse")
    _print_config("fuse", cfg)
    res = fuse([read_cloud(p) for p in args.clouds], cfg)
    write_cloud(args.out, res.cloud)
    print(_table([{"source": str(p), "input": n, "kept": k} for p, n, k in
                  zip(args.clouds, res.input_per_source, res.kept_per_source)], ["source", "input", "kept"]))
    print(f"fused cloud: {len(res.cloud)} points -> {args.out}")
    return 0


def cmd_mesh(args) -> int:
    from gsrecon.core.io.atomic import atomic_path
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.fusion import MeshConfig, mesh_cloud

    cfg = _stage_config(MeshConfig, args, "mesh")
    _print_config("mesh", cfg)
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
    from gsrecon.core.io import write_text
    from gsrecon.fusion.precision import precision_table, read_measurements, read_named_points

    table = precision_table(read_named_points(args.model), read_measurements(args.measured))
    print(table.to_markdown())
    if args.out:
        write_text(pathlib.Path(args.out).with_suffix(".csv"), table.to_csv())
        write_text(pathlib.Path(args.out).with_suffix(".md"), table.to_markdown())
    return 0


def cmd_distances(args) -> int:
    """Cloud-to-cloud or cloud-to-mesh distances (mean, RMSE, 95th percentile)."""
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.eval.cloud import cloud_to_mesh, distance_stats, distances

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


def cmd_ground(args) -> int:
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.geom.ground import GroundConfig, ground_filter, write_ground

    cfg = _stage_config(GroundConfig, args, "ground")
    _print_config("ground", cfg)
    cloud = read_cloud(args.cloud)
    t0 = time.perf_counter()
    try:
        res = ground_filter(cloud.xyz, cfg)
    except InputDataError as e:
        raise InputDataError(f"{args.cloud}: {e}") from None
    rep = write_ground(args.out, cloud, res, source=str(args.cloud), config=cfg)
    p = res.params
    print(f"ground {rep['ground']} / {rep['points']} points ({100 * rep['ground_share']:.1f} %), "
          f"low noise {rep['low_noise']}; spacing {p.spacing_m:.2f} m -> cloth {p.cloth_resolution_m:.2f} m, "
          f"rigidness {p.rigidness}; {time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def cmd_buildings(args) -> int:
    import dataclasses

    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.core.io.rasters import read_raster
    from gsrecon.geom.buildings import LODS, BuildingsConfig, reconstruct, write_buildings

    cfg = _stage_config(BuildingsConfig, args, "buildings")
    method = args.method
    if args.lod:
        implied = "lines" if args.lod == "1.3" and args.ortho else LODS[args.lod]
        lod_of = {"boxes": "1.2", "lines": "1.3", "planes": "1.3", "lod22": "2.2"}
        if method and lod_of[method] != args.lod:
            raise ConfigError(f"--method {method} builds LoD{lod_of[method]}, not the --lod {args.lod} asked for")
        method = method or implied
    if method:
        cfg = dataclasses.replace(cfg, method=method)
    _print_config("buildings", cfg)
    cloud = read_cloud(args.cloud)
    mask, grid = (None, None)
    if args.tree_mask:
        mask, grid = read_raster(args.tree_mask, sidecar=args.tree_mask_grid)
    ortho, ortho_grid = (None, None)
    if args.ortho:
        ortho, ortho_grid = read_raster(args.ortho, sidecar=args.ortho_grid)
        if ortho.ndim not in (2, 3):
            raise InputDataError(f"{args.ortho}: an orthophoto must be a grey or colour image, got shape {ortho.shape}")
    t0 = time.perf_counter()
    try:
        res = reconstruct(cloud.xyz, cfg, rgb=cloud.fields.get("rgb"), tree_mask=mask, mask_grid=grid,
                          ortho=ortho, ortho_grid=ortho_grid)
    except InputDataError as e:
        raise InputDataError(f"{args.cloud}: {e}") from None
    rep = write_buildings(args.out, res, source=str(args.cloud), config=cfg, ortho=ortho, ortho_grid=ortho_grid)
    print(_table([r.to_json() for r in res.records], ["id", "status", "n_points", "height_m", "rmse_m", "coverage",
                                                       "footprint_area_m2", "valid"]))
    print(f"{rep['models']} models ({rep['valid']} valid solids) of {rep['buildings']} candidates in "
          f"{time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0 if rep["valid"] == rep["models"] else 1


def cmd_sfm(args) -> int:
    from gsrecon.sfm import SfmConfig, run_sfm

    cfg = _stage_config(SfmConfig, args, "sfm")
    if args.known_poses:
        import dataclasses

        cfg = dataclasses.replace(cfg, known_poses=True)
    _print_config("sfm", cfg)
    res = run_sfm(args.images, args.out, cfg, cameras_json=args.cameras, gcp_file=args.gcps)
    print(_table([{"step": k, "seconds": v} for k, v in res.timings_s.items()], ["step", "seconds"]))
    geo = ""
    if res.georef_method == "gcp":
        check = f", left-out check RMSE {res.gcp_check_rmse_m:.3f} m" if res.gcp_check_rmse_m is not None else ""
        geo = f", georeferenced by control points (residual RMSE {res.georef_rmse_m:.3f} m{check})"
    elif res.georef_method == "camera_centres":
        geo = f", georeferenced by camera centres (residual RMSE {res.georef_rmse_m:.3f} m)"
    print(f"registered {res.n_registered}/{res.n_images} images, {res.n_points} points{geo} -> {res.out}")
    if res.other_models:
        print(f"other (smaller) models not kept: {res.other_models} registered images")
    return 0


def cmd_partition(args) -> int:
    from gsrecon.sfm import PartitionConfig, partition

    cfg = _stage_config(PartitionConfig, args, "partition")
    _print_config("partition", cfg)
    res = partition(args.sfm, args.out, cfg)
    print(_table([{"block": b["id"], "images": b["n_images"], "points": b["n_points"], "status": b["status"]}
                  for b in res.blocks], ["block", "images", "points", "status"]))
    print(f"{len(res.usable)} of {len(res.blocks)} blocks usable; {res.n_outliers} outlier points removed "
          f"-> {pathlib.Path(args.out) / 'blocks.json'}")
    return 0


def cmd_fit(args) -> int:
    from gsrecon.splat.fit import FitConfig, fit, quality_config

    base = quality_config(args.quality) if args.quality else FitConfig()
    cfg = _stage_config(FitConfig, args, "fit", base=base)
    _print_config("fit", cfg)
    from gsrecon.splat.executors import RayConfig

    ray_cfg = RayConfig(address=args.ray_address, cpus_per_task=args.ray_cpus, gpus_per_task=args.ray_gpus)
    res = fit(args.blocks, args.out, cfg, block_id=args.block, images_dir=args.images,
              resume=not args.restart, executor=args.executor, ray_cfg=ray_cfg)
    print(_table([{"block": b.block_id, "status": b.status, "gaussians": b.n_gaussians, "train": b.n_train,
                   "test": b.n_test, "test_psnr_db": b.test.get("psnr_db"), "test_ssim": b.test.get("ssim"),
                   "seconds": b.seconds} for b in res.blocks],
                 ["block", "status", "gaussians", "train", "test", "test_psnr_db", "test_ssim", "seconds"]))
    st = res.scene_test
    if st.get("n_views"):
        print(f"held-out views of the merged blocks: {st['n_views']}, PSNR {st['psnr_db']:.2f} dB, "
              f"SSIM {st['ssim']:.3f}")
    print(f"-> {pathlib.Path(args.out) / 'fit.json'}")
    return 0


def cmd_export(args) -> int:
    from gsrecon.splat.export import ExportConfig, OrthoConfig, export_dense, export_ortho

    cfg = _stage_config(ExportConfig, args, "export")
    _print_config("export", cfg)
    if args.out:
        res = export_dense(args.fit, args.out, cfg)
        print(f"{res.n_points} points ({', '.join(f'{k}: {v}' for k, v in res.per_block.items())}) -> {args.out}")
    if args.ortho:
        info = export_ortho(args.fit, args.ortho, OrthoConfig(gsd_m=args.gsd))
        g = info["grid"]
        print(f"orthophoto + DSM {g['width']}x{g['height']} px at {args.gsd} m, {info['coverage']:.1%} covered "
              f"-> {args.ortho}/ortho.tif, dsm.tif")
    if not args.out and not args.ortho:
        raise SystemExit("gsrecon export: give --out DENSE.ply and/or --ortho DIR")
    return 0


def cmd_evaluate_mask(args) -> int:
    from gsrecon.core.io import write_json
    from gsrecon.core.io.rasters import read_image
    from gsrecon.eval.masks import mask_metrics

    m = mask_metrics(read_image(args.pred, grayscale=True), read_image(args.gt, grayscale=True))
    print(_table([{k: v for k, v in m.items()}], list(m)))
    if args.out:
        write_json(args.out, {"pred": str(args.pred), "gt": str(args.gt), **m})
    return 0


def cmd_evaluate(args) -> int:
    from gsrecon.core.io import write_json
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.eval.cloud import cloud_metrics

    gt = pathlib.Path(args.gt)
    if gt.is_dir():
        gt = gt / "gt" / "surface.ply" if (gt / "gt").is_dir() else gt / "surface.ply"
    thresholds = tuple(float(t) for t in args.thresholds.split(","))
    m = cloud_metrics(read_cloud(args.pred).xyz, read_cloud(gt).xyz, thresholds)
    rows = [{"threshold_m": t, "precision": m.precision[t], "recall": m.recall[t], "fscore": m.fscore[t]}
            for t in thresholds]
    print(f"accuracy mean {m.accuracy_mean_m:.4f} m (median {m.accuracy_median_m:.4f}), completeness mean "
          f"{m.completeness_mean_m:.4f} m (median {m.completeness_median_m:.4f}); {m.n_pred} predicted, "
          f"{m.n_ref} reference points ({gt}); {m.n_outside} predicted points outside the reference area left out")
    print(_table(rows, ["threshold_m", "precision", "recall", "fscore"]))
    if args.out:
        write_json(args.out, {"pred": str(args.pred), "gt": str(gt), **m.to_json()})
    return 0


def cmd_evaluate_buildings(args) -> int:
    from gsrecon.core.io import write_json
    from gsrecon.eval.buildings import evaluate_buildings

    m = evaluate_buildings(args.pred, args.gt)
    print(_table(m["buildings"], ["gt", "pred", "iou", "predicted", "ground_truth", "correct", "precision",
                                  "recall", "f1", "height_rmse_m", "surface_rmse_m", "surface_p95_m"]))
    pl = m["planes"]
    print(f"roof planes: precision {pl['precision']:.3f}, recall {pl['recall']:.3f}, F1 {pl['f1']:.3f} "
          f"(angle <= {pl['thresholds']['angle_deg']} deg, offset <= {pl['thresholds']['offset_m']} m, "
          f"IoU >= {pl['thresholds']['iou']}); mean footprint IoU {m['mean_footprint_iou']:.3f}")
    if m["mean_surface_rmse_m"] is not None:
        print(f"geometry (mean per building): roof height RMSE {m['mean_height_rmse_m']:.3f} m, model-to-truth "
              f"surface distance RMSE {m['mean_surface_rmse_m']:.3f} m, 95th percentile {m['mean_surface_p95_m']:.3f} m")
    if args.out:
        write_json(args.out, m)
    return 0


def cmd_train_treeseg(args) -> int:
    from gsrecon.seg.train import cli_main

    cli_main(args.lightning_args)
    return 0


def cmd_export_onnx(args) -> int:
    from gsrecon.seg.export import export_onnx, load_checkpoint

    worst = export_onnx(load_checkpoint(args.checkpoint), args.out, opset=args.opset)
    print(f"exported {args.checkpoint} -> {args.out} (ONNX Runtime vs PyTorch: max |diff| {worst:.2e})")
    return 0


def cmd_segment(args) -> int:
    from gsrecon.seg.infer import SegmentConfig, segment

    cfg = _stage_config(SegmentConfig, args, "segment")
    _print_config("segment", cfg)
    t0 = time.perf_counter()
    info = segment(args.ortho, args.model, args.out, cfg)
    dt = time.perf_counter() - t0
    print(f"segmented {info['width']}x{info['height']} px with {info['runtime']} in {dt:.1f} s "
          f"({info['width'] * info['height'] / dt / 1e6:.2f} MPix/s); tree share {info['tree_fraction']:.1%} "
          f"-> {args.out}")
    return 0


def cmd_stages(args) -> int:
    from gsrecon.pipeline import STAGES

    print(_table([{"stage": s.name, "built": "yes" if s.built else (f"waiting ({s.issue})" if s.waits else
                                                                       f"not yet ({s.issue})"), "what": s.what}
                  for s in STAGES], ["stage", "built", "what"]))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gsrecon", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"gsrecon {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic UAV town and its ground truth")
    s.add_argument("--preset", choices=sorted(PRESETS), default=None)
    s.add_argument("--seed", type=int, default=None)
    _add_config(s)
    s.add_argument("--out", required=True, help="output folder")
    _add_common(s)
    s.set_defaults(func=cmd_synth)

    r = sub.add_parser("run", help="run the pipeline stages in one run folder")
    _add_config(r)
    r.add_argument("--out", required=True, help="run folder, e.g. runs/demo")
    _add_common(r)
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("validate", help="validate a CityJSON file (schema, references, watertight solids)")
    v.add_argument("file")
    v.add_argument("--schema-only", action="store_true")
    _add_common(v)
    v.set_defaults(func=cmd_validate)

    rg = _command(sub, "register", cmd_register, "register a source cloud onto a target (similarity + ICP)")
    rg.add_argument("--source", required=True)
    rg.add_argument("--target", required=True)
    rg.add_argument("--pairs", help="CSV name,xs,ys,zs,xt,yt,zt of homonymous points")
    rg.add_argument("--out", required=True, help="folder for transform.json and the registered cloud")

    fu = _command(sub, "fuse", cmd_fuse, "fuse registered clouds (denser source wins per cell)")
    fu.add_argument("clouds", nargs="+")
    fu.add_argument("--out", required=True)

    me = _command(sub, "mesh", cmd_mesh, "mesh a cloud (Poisson or ball pivoting)")
    me.add_argument("cloud")
    me.add_argument("--out", required=True, help=".ply, .obj or .stl")

    pr = _command(sub, "precision", cmd_precision, "model vs field distances: delta and sigma (Table 1 layout)",
                  config=False)
    pr.add_argument("--model", required=True, help="CSV name,x,y,z of points picked on the model")
    pr.add_argument("--measured", required=True, help="CSV from,to,measured_m of field distances")
    pr.add_argument("--out", help="write OUT.csv and OUT.md")

    gr = _command(sub, "ground", cmd_ground, "ground / non-ground classification and DTM (CSF + re-test)")
    gr.add_argument("cloud", help=".las, .laz or .ply")
    gr.add_argument("--out", required=True, help="folder for ground.las, dtm.tif, report.json/.md")

    bu = _command(sub, "buildings", cmd_buildings, "building solids from a cloud (LoD2.2 over the roof planes, LoD1.2 boxes where that fails)")
    bu.add_argument("cloud", help=".las, .laz or .ply in a projected metric frame")
    bu.add_argument("--out", required=True, help="folder for buildings.city.json/.obj/.stl, footprints.geojson, ...")
    bu.add_argument("--tree-mask", help="tree mask raster (GeoTIFF, or PNG with a JSON grid sidecar)")
    bu.add_argument("--tree-mask-grid", help="the PNG mask's grid JSON (default: MASK.json)")
    bu.add_argument("--ortho", help="orthophoto in the cloud's frame (GeoTIFF, or an image with a JSON grid "
                                    "sidecar): the lines method reads roof lines from it")
    bu.add_argument("--ortho-grid", help="the orthophoto image's grid JSON (default: ORTHO.json)")
    bu.add_argument("--lod", choices=["1.2", "1.3", "2.2"],
                    help="level of detail: 1.2 boxes, 1.3 stepped blocks (lines with --ortho, else planes), "
                         "2.2 sloped roofs (default)")
    bu.add_argument("--method", choices=["boxes", "lines", "planes", "lod22"],
                    help="boxes (LoD1.2), lines (orthophoto roof lines, LoD1.3), planes (roof-plane outlines, "
                         "LoD1.3), lod22 (roof-plane partition, LoD2.2; the default)")

    sf = sub.add_parser("sfm", help="images -> georeferenced sparse model (pycolmap)")
    sf.add_argument("images")
    sf.add_argument("--out", required=True)
    sf.add_argument("--cameras", help="cameras.json with K, poses and GPS centres (default: IMAGES/../cameras.json)")
    sf.add_argument("--known-poses", action="store_true", help="skip mapping; triangulate from the given poses")
    sf.add_argument("--gcps", help="ground control points, OpenDroneMap gcp_list.txt (default: "
                                   "IMAGES/../gcp_list.txt when present)")
    _add_config(sf)
    _add_common(sf)
    sf.set_defaults(func=cmd_sfm)

    pa = sub.add_parser("partition", help="split the sparse model into blocks and assign images")
    pa.add_argument("sfm", help="folder written by gsrecon sfm")
    pa.add_argument("--out", required=True)
    _add_config(pa)
    _add_common(pa)
    pa.set_defaults(func=cmd_partition)

    fi = _command(sub, "fit", cmd_fit, "per-block Gaussian-splatting training (Lightning, checkpoints, TensorBoard)")
    fi.add_argument("blocks", help="blocks.json written by gsrecon partition (or its folder)")
    fi.add_argument("--out", required=True, help="folder for fit.json and one folder per block")
    fi.add_argument("--block", help="fit only this block id")
    fi.add_argument("--quality", choices=["draft", "default", "high"], help="iteration and densification budget")
    fi.add_argument("--images", help="images folder (default: the one recorded by gsrecon sfm)")
    fi.add_argument("--executor", choices=["local", "ray"], default="local")
    fi.add_argument("--restart", action="store_true", help="ignore existing checkpoints")
    fi.add_argument("--ray-address", help="Ray cluster to join (default: start a local instance)")
    fi.add_argument("--ray-cpus", type=int, default=1, help="CPUs per block task")
    fi.add_argument("--ray-gpus", type=float, default=0.0, help="GPUs per block task")

    ex = _command(sub, "export", cmd_export, "dense cloud, true orthophoto and DSM from fitted blocks")
    ex.add_argument("fit", help="folder written by gsrecon fit")
    ex.add_argument("--out", help="dense cloud (.ply, .las, .laz)")
    ex.add_argument("--ortho", help="folder for ortho.tif, dsm.tif, ortho.json")
    ex.add_argument("--gsd", type=float, default=0.1, help="orthophoto / DSM ground sample distance (m)")

    ev = sub.add_parser("evaluate", help="metrics against ground truth")
    evs = ev.add_subparsers(dest="what", required=True)
    ec = evs.add_parser("cloud", help="accuracy, completeness, precision/recall/F-score of a cloud")
    ec.add_argument("--pred", required=True)
    ec.add_argument("--gt", required=True, help="reference cloud, or a synth folder (uses gt/surface.ply)")
    ec.add_argument("--thresholds", default="0.2,0.5")
    ec.add_argument("--out", help="write the metrics as JSON")
    _add_common(ec)
    ec.set_defaults(func=cmd_evaluate)
    em = _command(evs, "mask", cmd_evaluate_mask, "Dice, IoU, accuracy of a binary mask against a reference mask",
                  config=False)
    em.add_argument("--pred", required=True)
    em.add_argument("--gt", required=True)
    em.add_argument("--out", help="write the metrics as JSON")

    eb = _command(evs, "buildings", cmd_evaluate_buildings, "footprint IoU and roof-plane precision/recall/F1",
                  config=False)
    eb.add_argument("--pred", required=True, help="folder written by gsrecon buildings")
    eb.add_argument("--gt", required=True, help="synth folder (or its gt/)")
    eb.add_argument("--out", help="write the metrics as JSON")

    tt = sub.add_parser("train-treeseg", help="train the tree U-Net (LightningCLI: fit --config configs/treeseg.yaml)",
                        add_help=False)
    tt.add_argument("lightning_args", nargs=argparse.REMAINDER)
    tt.set_defaults(func=cmd_train_treeseg, quiet=False, verbose=False)

    ex = sub.add_parser("export-onnx", help="checkpoint -> ONNX, checked against PyTorch with ONNX Runtime")
    ex.add_argument("checkpoint")
    ex.add_argument("--out", required=True)
    ex.add_argument("--opset", type=int, default=17)
    _add_common(ex)
    ex.set_defaults(func=cmd_export_onnx)

    sg = sub.add_parser("segment", help="tree mask of an orthophoto (sliding window, ONNX Runtime or PyTorch)")
    sg.add_argument("ortho")
    sg.add_argument("--model", required=True, help=".onnx (ONNX Runtime) or a checkpoint (PyTorch)")
    sg.add_argument("--out", required=True, help=".tif keeps the georeferencing; .png writes a sidecar .json")
    _add_config(sg)
    _add_common(sg)
    sg.set_defaults(func=cmd_segment)

    di = sub.add_parser("distances", help="cloud-to-cloud or cloud-to-mesh distances")
    di.add_argument("a", help="cloud")
    di.add_argument("b", help="reference cloud, or mesh (.obj/.stl/.ply with faces)")
    _add_common(di)
    di.set_defaults(func=cmd_distances)

    st = sub.add_parser("stages", help="list the stages and which are built")
    _add_common(st)
    st.set_defaults(func=cmd_stages)
    return p


def main(argv: list[str] | None = None) -> int:
    from gsrecon.core.runtime import configure_threads, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet, verbose=args.verbose)
    if args.quiet:
        os.environ["GSRECON_QUIET"] = "1"
    configure_threads()
    try:
        return args.func(args)
    except GsreconError as e:
        print(f"gsrecon: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gsrecon: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
