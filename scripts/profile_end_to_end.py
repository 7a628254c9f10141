#!/usr/bin/env python3
"""Where the end-to-end time of `fgcal calibrate` goes, per stage: one session calibrated twice in one
process (cold: the first pays the one-time loads — IERS tables, the catalog cache, lazy imports; warm:
what a batch or Monte Carlo run pays per session).

    python scripts/profile_end_to_end.py SESSION [--least-squares] [--no-report]

The stages are calibrate()'s own (Calibration.timings: astrometry, problem, the fit, results, the
detection record, the verdict) and then the command's: results.json's dict, the virtual camera's
accuracy for the summary, the text files (results.json, summary.txt, camchain.yaml, residuals.csv, …)
and report.html — everything `fgcal calibrate` does but the writing to disk. ``--least-squares``:
``Options(robust=False, image_motion=False)`` (the benchmark's ``ours_end_to_end``); default: the default
options (``ours_end_to_end_robust``). Peak RSS of the process is printed at the end.
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings
from pathlib import Path


def stages(session_dir: Path, least_squares: bool, report: bool) -> dict:
    from factorgraph_cal.analysis.virtual_camera import attitude_accuracy
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.inspection import report as rp
    from factorgraph_cal.io.results import calibration_files, results_dict
    from factorgraph_cal.io.session import read_session

    out = {}
    t = time.perf_counter()
    s = read_session(session_dir)
    out["read session"] = time.perf_counter() - t
    opts = cal.Options(robust=False, image_motion=False) if least_squares else cal.Options()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(s, opts)
    out.update({f"calibrate: {k}": v for k, v in c.timings.items()})
    t = time.perf_counter()
    res = results_dict(c)
    out["results dict"] = time.perf_counter() - t
    t = time.perf_counter()
    c.virtual_camera = attitude_accuracy(res, s, c.detections)
    out["virtual camera accuracy (summary)"] = time.perf_counter() - t
    t = time.perf_counter()
    files = calibration_files(c)
    out["text files (results.json, summary, camchain, residuals.csv, …)"] = time.perf_counter() - t
    if report:
        import json

        t = time.perf_counter()
        rp.build_html(json.loads(files["results.json"]), c.detections)
        out["report.html"] = time.perf_counter() - t
    out["total"] = sum(out.values())
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--least-squares", action="store_true", help="Options(robust=False, image_motion=False)")
    ap.add_argument("--no-report", action="store_true", help="leave report.html out")
    a = ap.parse_args()
    cold = stages(a.session, a.least_squares, not a.no_report)
    warm = stages(a.session, a.least_squares, not a.no_report)
    print("| stage | cold (s) | warm (s) |\n|---|---|---|")
    for k in cold:
        print(f"| {k} | {cold[k]:.3f} | {warm.get(k, float('nan')):.3f} |")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
