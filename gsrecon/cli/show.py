"""Seeing a run: ``gsrecon report RUN`` (the HTML report), ``gsrecon viewer RUN --out SITE [--serve PORT]``
(the offline Cesium site) and ``gsrecon serve SITE`` (a local static server of a site)."""

from __future__ import annotations

import pathlib

from gsrecon.cli.common import command, flag_values, run_stage, stage_config
from gsrecon.pipeline.run import STEP_NAMES
from gsrecon.viewer.serve import SiteServer


def cmd_report(args) -> int:
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.run) / "report"
    run_stage("report", {"run": args.run, "order": STEP_NAMES}, out, stage_config(args, "report"))
    print(f"open {(out / 'index.html').resolve()}")
    return 0


def serve(site, port: int) -> int:
    server = SiteServer(site, port)
    print(f"serving {pathlib.Path(site).resolve()} on {server.url} (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


def cmd_viewer(args) -> int:
    cfg = stage_config(args, "viewer", values=flag_values(args, "cesium"))
    run_stage("viewer", {"run": args.run, "order": STEP_NAMES}, args.out, cfg)
    return serve(args.out, args.serve) if args.serve is not None else 0


def cmd_serve(args) -> int:
    return serve(args.site, args.port)


def register(sub) -> None:
    r = command(sub, "report", cmd_report)
    r.add_argument("run", help="a run folder (gsrecon run --out RUN)")
    r.add_argument("--out", help="the report's folder (default: RUN/report)")
    v = command(sub, "viewer", cmd_viewer)
    v.add_argument("run", help="a run folder (gsrecon run --out RUN)")
    v.add_argument("--out", required=True, help="the site's folder")
    v.add_argument("--serve", type=int, metavar="PORT", help="then serve the site on http://127.0.0.1:PORT/")
    v.add_argument("--cesium", help="a CesiumJS Build/Cesium folder (default: GSRECON_CESIUM, else node_modules)")
    s = command(sub, "serve", cmd_serve, config=False)
    s.add_argument("site", help="a viewer site (gsrecon viewer ... --out SITE, or RUN/viewer)")
    s.add_argument("--port", type=int, default=8000)
