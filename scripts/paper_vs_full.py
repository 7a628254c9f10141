#!/usr/bin/env python3
"""The `paper` model against the `full` model by zenith-angle band (markdown table).

    python scripts/paper_vs_full.py [--stars 20000] [--seed 1]

Random directions over the sky (uniform on the sphere, Hipparcos-like proper
motions and parallaxes), three sites and three dates, the session-format example
weather at each site scaled to its height; the angle between the two models'
apparent ENU directions, RMS and maximum per band of the full model's zenith angle.
"""

import argparse

import numpy as np

from factorgraph_cal.sky import astrometry as am

SITES = [(55.75, 37.62, 180.0), (-24.63, -70.40, 2635.0), (52.08, 4.37, 5.0)]
DATES = ["2019-07-29T20:47:26Z", "2023-10-03T20:15:07Z", "2026-03-20T02:00:00Z"]
BANDS = [(0, 20), (20, 40), (40, 50), (50, 70)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stars", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    diffs, zens = [], []
    for lat, lon, h in SITES:
        for date in DATES:
            n = args.stars
            ra = rng.uniform(0, 360, n)
            dec = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
            pmra, pmdec = rng.normal(0, 50, n), rng.normal(0, 50, n)
            px = rng.exponential(10, n)
            w = dict(pressure_hpa=995.0 * np.exp(-h / 8400), temperature_c=4.0, relative_humidity=0.7,
                     wavelength_um=0.65)
            full = am.observed_enu(ra, dec, pmra, pmdec, px, 1991.25, date, lat, lon, h, **w)
            paper = am.observed_enu(ra, dec, pmra, pmdec, px, 1991.25, date, lat, lon, h, model="paper", **w)
            d = np.arctan2(np.linalg.norm(np.cross(full, paper), axis=1), np.sum(full * paper, axis=1))
            diffs.append(np.degrees(d) * 3600)
            zens.append(am.zenith_deg_of(full))
    d, z = np.concatenate(diffs), np.concatenate(zens)
    print(f"paper − full, {len(SITES)} sites × {len(DATES)} dates × {args.stars} random stars (seed {args.seed})\n")
    print("| zenith angle | stars | RMS (″) | max (″) |")
    print("|---|---|---|---|")
    for lo, hi in BANDS:
        m = (z >= lo) & (z < hi)
        print(f"| {lo}–{hi}° | {m.sum()} | {np.sqrt(np.mean(d[m] ** 2)):.3f} | {d[m].max():.3f} |")


if __name__ == "__main__":
    main()
