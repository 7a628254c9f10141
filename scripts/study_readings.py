#!/usr/bin/env python3
"""Issue 6's "two versus three cameras within 30 %" read four ways on one session, R by R.

    python scripts/study_readings.py [SESSION] [--calibration OUT/results.json]

(defaults: data/sample-session and data/sample-session-calibration/results.json.) For each R = 6 … 17:
the worst pair's σ_X over the triple's − 1, with the star selection ``brightest`` (the published rule)
or ``balanced`` (virtual_camera.select_stars), against the calibrated ψ_n (the published reference,
``fgcal study``) or the simulator's true attitudes (``fgcal study --reference truth``), and the
pairs' mean excess beside each; a markdown table. The same numbers as the four ``fgcal study``
runs' study.csv files. Then, for R = 6 … 9, in how many frames one camera of a pair holds at most one
of the pair's R brightest stars.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import study
from factorgraph_cal.io.session import read_session
from factorgraph_cal.analysis.virtual_camera import VirtualCamera, frame_stars, select_stars

R_CHECK = range(6, 18)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("session", nargs="?", type=Path, default=Path("data/sample-session"))
    ap.add_argument("--calibration", type=Path, default=Path("data/sample-session-calibration/results.json"))
    args = ap.parse_args(argv)
    session = read_session(args.session)
    vc = VirtualCamera.from_results(args.calibration, session)
    stars = frame_stars(session, vc)
    truth = study.truth_reference(session, vc)[0] if session.truth is not None else None
    everything = "+".join(vc.cameras)
    readings = {}
    for selection in ("brightest", "balanced"):
        for name, ref in (("ψ_n", None), ("truth", truth)):
            if name == "truth" and truth is None:
                continue
            rows, _ = study.run_study(vc, stars, r_range=R_CHECK, selection=selection, truth=ref)
            readings[f"{selection}, vs {name}"] = {(r["configuration"], r["R"]): r["sigma_arcsec"] for r in rows}
    partial = [c for c in ("+".join(x) for x in study.configurations(vc.cameras)) if "+" in c and c != everything]
    print("worst pair (pairs' mean) above the triple, σ_X; " + str(args.session))
    print("| R | " + " | ".join(readings) + " |")
    print("|---" * (len(readings) + 1) + "|")
    worst = {k: [] for k in readings}
    for R in R_CHECK:
        cells = []
        for k, s in readings.items():
            ex = {c: s[c, R] / s[everything, R] - 1 for c in partial}
            w = max(ex, key=ex.get)
            worst[k].append(ex[w])
            cells.append(f"{100 * ex[w]:.0f} % {w} ({100 * np.mean(list(ex.values())):.0f} %)")
        print(f"| {R} | " + " | ".join(cells) + " |")
    print("| worst | " + " | ".join(f"{100 * max(v):.0f} %" for v in worst.values()) + " |")
    print(f"\nframes (of {len(stars)}) where one camera of a pair holds at most one of its R brightest stars "
          "(the published rule), by that camera")
    for R in range(6, 10):
        cells = []
        for c in partial:
            ids = c.split("+")
            few = {i: 0 for i in ids}
            for fs in stars.values():
                idx = np.flatnonzero(np.isin(fs.camera, ids))
                if len(idx) < R:
                    continue
                cams = fs.camera[idx[select_stars(fs.camera[idx], R, "brightest")]]
                for i in ids:
                    few[i] += int(np.sum(cams == i) <= 1)
            cells.append(f"{c}: " + ", ".join(f"{i} {n}" for i, n in few.items()))
        print(f"R = {R}: " + "; ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
