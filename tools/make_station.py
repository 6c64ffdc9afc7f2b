"""The synthetic station file shipped for the demo (gsrecon/cfd/station_synthetic.csv):

    python tools/make_station.py --out gsrecon/cfd/station_synthetic.csv

One year of hourly means (8760 records), directions from a mixture of a prevailing west-south-west wind
and a weaker north-east one, speeds per record from a Weibull of shape 2 whose scale depends on the
direction (about 4.5 m/s from the west, 3 m/s from the north-east, 2 m/s otherwise). Seeded: the same file
every time.
"""

from __future__ import annotations

import argparse

import numpy as np


def make(seed: int = 0, n: int = 8760) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    which = rng.choice(3, size=n, p=[0.55, 0.25, 0.20])
    d = np.where(which == 0, rng.normal(255, 25, n), np.where(which == 1, rng.normal(45, 20, n),
                                                               rng.uniform(0, 360, n)))
    d = np.mod(np.round(d / 10) * 10, 360)
    scale = np.choose(which, [4.5, 3.0, 2.0])
    s = scale * rng.weibull(2.0, n)
    return d, np.round(s, 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    d, s = make(args.seed)
    with open(args.out, "w") as fh:
        fh.write("hour,direction_deg,speed_ms\n")
        for i, (a, v) in enumerate(zip(d, s)):
            fh.write(f"{i},{a:.0f},{v:.2f}\n")
    print(f"{len(s)} records -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
