"""The pictures of docs/img: the viewer of a run folder and two screens of its report, taken in Debian's
Chromium (gsrecon.viewer.browser). The run needs its viewer and report steps done (`make demo` does both).

    .venv/bin/python tools/screenshots.py runs/demo --out docs/img --name demo
        -> viewer_demo.png, report_demo_stages.png, report_demo_buildings.png
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from PIL import Image

from gsrecon.viewer import browser
from gsrecon.viewer.serve import SiteServer


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=pathlib.Path)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("docs/img"))
    p.add_argument("--name", default="demo", help="the pictures' name: viewer_NAME.png, report_NAME_*.png")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    server = SiteServer(args.run / "viewer").start()
    try:
        page = browser.load(server.url, timeout_s=300)
    finally:
        server.stop()
    if page.title != "READY":
        print(f"the viewer did not get ready: {page.title}", file=sys.stderr)
        return 1
    Image.fromarray(page.image).save(args.out / f"viewer_{args.name}.png", optimize=True)
    report = (args.run / "report" / "index.html").resolve()
    doc = browser.load_document(report.as_uri(), scroll_to=("buildings",))
    Image.fromarray(doc.image).save(args.out / f"report_{args.name}_stages.png", optimize=True)
    Image.fromarray(doc.sections["buildings"]).save(args.out / f"report_{args.name}_buildings.png", optimize=True)
    print(f"viewer ready in {page.seconds:.0f} s; pictures in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
