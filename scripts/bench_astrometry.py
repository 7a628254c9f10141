#!/usr/bin/env python3
"""Benchmark the session-level astrometry: star-frame pairs per second, full and paper models.

    python scripts/bench_astrometry.py [--frames 500] [--stars-per-frame 200] [--repeats 5]

100 000 (star, frame) pairs over 500 frames by default: Hipparcos stars brighter than
mag 8 near the zenith of a site, one UTC frame every 2 s. Prints the median of the
repeats (the target of issue 3: under 1 s for the full model).
"""

import argparse
import json
import statistics
import time

import numpy as np
from astropy import units as u
from astropy.time import Time

from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.sky.catalog import load_hipparcos


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--stars-per-frame", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    cat = load_hipparcos().brighter_than(8.0)
    rng = np.random.default_rng(1)
    n_pairs = args.frames * args.stars_per_frame
    star_index = rng.integers(0, len(cat), n_pairs)
    frame_index = np.repeat(np.arange(args.frames), args.stars_per_frame)
    times = Time("2023-10-03T20:00:00", scale="utc") + np.arange(args.frames) * 2.0 * u.s
    site = am.Site(55.75, 37.62, 180.0)
    atm = am.Atmosphere.at_site(180.0, 995.0, 4.0, 0.7, 0.65)
    eop = am.earth_orientation(times)

    rows = []
    for model in ("full", "paper"):
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            am.apparent_enu_pairs(cat, star_index, times, frame_index, site, atm, eop, model)
            runs.append(time.perf_counter() - t0)
        rows.append({"model": model, "n_frames": args.frames, "n_pairs": n_pairs,
                     "seconds_median": statistics.median(runs), "repeats": args.repeats})
    for r in rows:
        print(json.dumps(r))
    for r in rows:
        print(f"{r['model']:>5}: {r['n_pairs']} star-frames over {r['n_frames']} frames in "
              f"{r['seconds_median']:.3f} s (median of {r['repeats']})")


if __name__ == "__main__":
    main()
