#!/usr/bin/env python3
"""Where the end-to-end time goes: one session calibrated twice in one process (cold: the first
calibration pays the one-time loads — IERS tables, the catalog cache, lazy imports; warm: what a
batch or Monte Carlo run pays per session), each stage timed.

    python scripts/profile_end_to_end.py SESSION [--robust]

The same steps as calibrate.calibrate (robust=False, image_motion=False unless --robust).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def stages(session_dir: Path, robust: bool) -> dict:
    from factorgraph_cal.sky import astrometry as am
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.io.session import read_session
    out = {}
    t = time.perf_counter()
    s = read_session(session_dir)
    out["read session"] = time.perf_counter() - t
    t = time.perf_counter()
    d = am.session_star_directions(s, "full", None)
    out["astrometry"] = time.perf_counter() - t
    t = time.perf_counter()
    pb, _ = cal.build_problem(s, d)
    cal.preflight(pb)
    out["problem + preflight"] = time.perf_counter() - t
    sigma_c = cal.DEFAULT_IMAGE_MOTION_ARCSEC * cal.ARCSEC_RAD if robust else None
    gopt = gr.GraphOptions(True, sigma_c, None)
    t = time.perf_counter()
    v = gr.initial_values(pb, gopt)
    out["initial values"] = time.perf_counter() - t
    t = time.perf_counter()
    f = cal.fit(pb, gopt, robust=robust, init_values=v)
    out["fit (rounds, solves, covariance)"] = time.perf_counter() - t
    t = time.perf_counter()
    cal._covariances(f)
    out["results covariance"] = time.perf_counter() - t
    out["total"] = sum(out.values())
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--robust", action="store_true")
    a = ap.parse_args()
    cold = stages(a.session, a.robust)
    warm = stages(a.session, a.robust)
    print("| stage | cold (s) | warm (s) |\n|---|---|---|")
    for k in cold:
        print(f"| {k} | {cold[k]:.3f} | {warm[k]:.3f} |")


if __name__ == "__main__":
    main()
