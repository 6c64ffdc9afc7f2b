"""The image stages: ``sfm``, ``partition``, ``fit``, ``export``, ``segment``, and ``canopy`` (the tree
model's labels from lidar)."""

from __future__ import annotations

import pathlib

from gsrecon.cli.common import command, flag_values, run_stage, stage_config
from gsrecon.splat.config import DEVICES, RayConfig


def cmd_sfm(args) -> int:
    values = {**({"known_poses": True} if args.known_poses else {}), **({"crs": args.crs} if args.crs else {})}
    cfg = stage_config(args, "sfm", values=values or None)
    run_stage("sfm", {"images": args.images, "cameras": args.cameras, "gcps": args.gcps}, args.out, cfg)
    return 0


def cmd_partition(args) -> int:
    run_stage("partition", {"sfm": args.sfm}, args.out, stage_config(args, "partition"))
    return 0


def cmd_fit(args) -> int:
    cfg = stage_config(args, "fit", preset=args.quality, values={"device": args.device} if args.device else None)
    ray_cfg = RayConfig(address=args.ray_address, cpus_per_task=args.ray_cpus, gpus_per_task=args.ray_gpus)
    report = run_stage("fit", {"blocks": args.blocks, "images": args.images}, args.out, cfg, block_id=args.block,
                       resume=not args.restart, executor=args.executor, ray_cfg=ray_cfg)
    st = report.summary["scene_test"]
    if st.get("n_views"):
        print(f"held-out views of the merged blocks: {st['n_views']}, PSNR {st['psnr_db']:.2f} dB, "
              f"SSIM {st['ssim']:.3f}")
    return 0


def cmd_export(args) -> int:
    if not args.out and not args.ortho:
        raise SystemExit("gsrecon export: give --out DENSE.ply and/or --ortho DIR")
    parts = tuple(p for p, given in (("dense", args.out), ("ortho", args.ortho)) if given)
    out = pathlib.Path(args.ortho or pathlib.Path(args.out).parent)
    values = {"device": args.device} if args.device else None
    run_stage("export", {"fit": args.fit}, out, stage_config(args, "export", values=values),
              dense=pathlib.Path(args.out) if args.out else None,
              ortho_dir=pathlib.Path(args.ortho) if args.ortho else None, gsd_m=args.gsd, parts=parts)
    return 0


def cmd_segment(args) -> int:
    out = pathlib.Path(args.out)
    values = {"bands": [int(b) for b in args.bands.split(",")]} if args.bands else None
    run_stage("segment", {"ortho": args.ortho, "model": args.model, "crs": args.crs}, out.parent,
              stage_config(args, "segment", values=values),
              mask=out)
    return 0


def cmd_canopy(args) -> int:
    cfg = stage_config(args, "canopy", values=flag_values(args, "classes"))
    run_stage("canopy", {"cloud": args.cloud, "ortho": args.ortho}, args.out, cfg)
    return 0


def register(sub) -> None:
    sf = command(sub, "sfm", cmd_sfm)
    sf.add_argument("images")
    sf.add_argument("--out", required=True)
    sf.add_argument("--cameras", help="cameras.json with K, poses and GPS centres (default: IMAGES/../cameras.json)")
    sf.add_argument("--known-poses", action="store_true", help="skip mapping; triangulate from the given poses")
    sf.add_argument("--gcps", help="ground control points, OpenDroneMap gcp_list.txt (default: "
                                   "IMAGES/../gcp_list.txt when present)")
    sf.add_argument("--crs", help="projected CRS for the photos' GPS, e.g. EPSG:2056 (default: the site's UTM zone)")

    pa = command(sub, "partition", cmd_partition)
    pa.add_argument("sfm", help="folder written by gsrecon sfm")
    pa.add_argument("--out", required=True)

    fi = command(sub, "fit", cmd_fit)
    fi.add_argument("blocks", help="blocks.json written by gsrecon partition (or its folder)")
    fi.add_argument("--out", required=True, help="folder for fit.json and one folder per block")
    fi.add_argument("--block", help="fit only this block id")
    fi.add_argument("--quality", choices=["draft", "default", "high"], help="iteration and densification budget")
    fi.add_argument("--images", help="images folder (default: the one recorded by gsrecon sfm)")
    fi.add_argument("--device", help=f"torch device: {DEVICES} (default: the config's, auto)")
    fi.add_argument("--executor", choices=["local", "ray"], default="local")
    fi.add_argument("--restart", action="store_true", help="ignore existing checkpoints")
    fi.add_argument("--ray-address", help="Ray cluster to join (default: start a local instance)")
    fi.add_argument("--ray-cpus", type=int, default=1, help="CPUs per block task")
    fi.add_argument("--ray-gpus", type=float, default=0.0, help="GPUs per block task")

    ex = command(sub, "export", cmd_export)
    ex.add_argument("fit", help="folder written by gsrecon fit")
    ex.add_argument("--out", help="dense cloud (.ply, .las, .laz)")
    ex.add_argument("--ortho", help="folder for ortho.tif, dsm.tif, ortho.json")
    ex.add_argument("--gsd", type=float, default=0.1, help="orthophoto / DSM ground sample distance (m)")
    ex.add_argument("--device", help=f"torch device of the depth maps: {DEVICES} (default: the config's, auto)")

    sg = command(sub, "segment", cmd_segment)
    sg.add_argument("ortho")
    sg.add_argument("--model", required=True, help=".onnx (ONNX Runtime) or a checkpoint (PyTorch)")
    sg.add_argument("--out", required=True, help=".tif keeps the georeferencing; .png writes a sidecar .json")
    sg.add_argument("--crs", help="the CRS of an orthophoto that names none, e.g. EPSG:2056")
    sg.add_argument("--bands", help="the orthophoto's bands to read as R,G,B (1-based), e.g. 1,2,3 for RGBA or RGBN")

    ca = command(sub, "canopy", cmd_canopy)
    ca.add_argument("cloud", help=".las, .laz or .ply (ASPRS classes 2 and 3-5 used where plausible)")
    ca.add_argument("--ortho", required=True, help="the orthophoto (GeoTIFF) whose grid and CRS the labels take")
    ca.add_argument("--out", required=True, help="folder for canopy.tif and report.json")
    ca.add_argument("--classes", choices=["auto", "use", "ignore"], help="the cloud's classes (default auto)")
