#!/usr/bin/env python3
"""The configuration study over many skies: how often two cameras come within 30 % of three, and 3× of one.

    python scripts/study_skies.py [--preset paper] [--starts 2023-10-03T17:00:00Z,...] [--seeds 1]
        [--work DIR] [--keep]

For each start time (the sky overhead) and seed: ``fgcal simulate`` the preset with ``[scene] start_utc``
overridden and ``fgcal calibrate``; then the study of ``fgcal study`` (study.run_study) for both star
selections (``brightest``, the published rule, and ``balanced``) and, per session and selection, over
R = 6 … 17: the largest excess of a pair's σ_X over the triple's (σ_X against the calibrated ψ_n, as
study.csv has it; and against the simulator's true attitudes, after removing the one constant rotation
between the estimated and the true VF, which no configuration can see — as ``fgcal study --reference
truth``, study.truth_reference) and the smallest gain (best single camera over the worst multi-camera
configuration, against ψ_n). One markdown row per session and selection, then how many sessions meet issue 6's two criteria (gain ≥ 3×, excess ≤ 30 %).
"""

import argparse
import contextlib
import io
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import study
from factorgraph_cal.cli import main as fgcal
from factorgraph_cal.io.session import read_session
from factorgraph_cal.analysis.virtual_camera import VirtualCamera, frame_stars

R_CHECK = range(6, 18)
DEFAULT_STARTS = ("2023-10-03T17:00:00Z,2023-10-03T18:30:00Z,2023-10-03T19:00:00Z,2023-10-03T20:00:00Z,"
                  "2023-10-03T21:30:00Z,2023-10-03T23:00:00Z,2023-10-04T00:30:00Z,2023-10-04T02:00:00Z")


def _point_cluster_excess(session):
    """Geometry alone: each camera's stars as one point at its true optical axis b_i, equal weights;
    ``σ ∝ sqrt(tr K)``, ``K = (Σ_i (I − b_i b_iᵀ))⁻¹`` (method.md §7): each pair's σ over the triple's − 1."""
    b = {c.id: c.R_vf_cam[:, 2] for c in session.truth.cameras}

    def tr_K(ids):
        return float(np.trace(np.linalg.inv(sum(np.eye(3) - np.outer(b[i], b[i]) for i in ids) / len(ids))))

    every = tr_K(list(b))
    return {"+".join(c): np.sqrt(tr_K(c) / every) - 1 for c in study.configurations(list(b)) if len(c) == 2}


def _summary(sigma, cameras):
    """((largest pair excess over the triple, its pair, its R), smallest gain) over R_CHECK."""
    s = study.configuration_summary(sigma, cameras, R_CHECK)
    e = s["excess"] or {"value": np.nan, "configuration": "", "R": 0}
    return (e["value"], e["configuration"], e["R"]), (s["gain"] or {"value": np.nan})["value"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--starts", default=DEFAULT_STARTS, help="comma-separated UTC start times")
    ap.add_argument("--seeds", default="1", help="comma-separated simulator seeds")
    ap.add_argument("--work", type=Path, help="working directory (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the simulated sessions and their outputs")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="fgcal-skies-"))
    work.mkdir(parents=True, exist_ok=True)
    print("| start (UTC) | seed | selection | worst pair − triple, vs ψ_n | vs truth | smallest gain |")
    print("|---|---|---|---|---|---|")
    rows = []
    try:
        for start in args.starts.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                tag = f"{start.replace(':', '')}-s{seed}"
                cfg = work / f"{tag}.toml"
                cfg.write_text(f'[scene]\nstart_utc = "{start}"\n')
                sess_dir, out = work / tag, work / f"{tag}-cal"
                for d in (sess_dir, out):
                    shutil.rmtree(d, ignore_errors=True)
                with contextlib.redirect_stdout(io.StringIO()):  # keep the table readable
                    codes = [fgcal(["simulate", str(sess_dir), "--preset", args.preset, "--config", str(cfg),
                                    "--seed", str(seed), "--quiet"]),
                             fgcal(["calibrate", str(sess_dir), "-o", str(out), "--no-report", "--quiet"])]
                if any(codes):
                    print(f"| {start} | {seed} | | failed (exit codes {codes}) | | |")
                    continue
                session = read_session(sess_dir)
                if not rows:
                    geo = _point_cluster_excess(session)
                    print("| (geometry: point clusters at the true axes, equal weights) | | | "
                          + ", ".join(f"{c} {100 * v:.0f} %" for c, v in geo.items()) + " | | |")
                vc = VirtualCamera.from_results(out / "results.json", session)
                stars = frame_stars(session, vc)
                for selection in ("brightest", "balanced"):
                    table, _ = study.run_study(vc, stars, r_range=R_CHECK, selection=selection)
                    psi = {(r["configuration"], r["R"]): r["sigma_arcsec"] for r in table}
                    (ex_psi, pair, r_psi), gain = _summary(psi, vc.cameras)
                    on_truth, _ = study.run_study(vc, stars, r_range=R_CHECK, selection=selection,
                                                  truth=study.truth_reference(session, vc)[0])
                    (ex_true, pair_t, r_true), _ = _summary(
                        {(r["configuration"], r["R"]): r["sigma_arcsec"] for r in on_truth}, vc.cameras)
                    rows.append((selection, ex_psi, ex_true, gain))
                    print(f"| {start} | {seed} | {selection} | {100 * ex_psi:.1f} % ({pair}, R = {r_psi}) "
                          f"| {100 * ex_true:.1f} % ({pair_t}, R = {r_true}) | {gain:.1f}× |", flush=True)
                if not args.keep:
                    shutil.rmtree(sess_dir), shutil.rmtree(out)
    finally:
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    for selection in ("brightest", "balanced"):
        a = np.array([r[1:] for r in rows if r[0] == selection])
        if len(a):
            print(f"\n{selection}, {len(a)} sessions: gain ≥ 3× in {int(np.sum(a[:, 2] >= 3))}; worst pair within 30 % "
                  f"of the triple vs ψ_n in {int(np.sum(a[:, 0] <= 0.30))}, vs truth in {int(np.sum(a[:, 1] <= 0.30))}; "
                  f"both (vs ψ_n) in {int(np.sum((a[:, 2] >= 3) & (a[:, 0] <= 0.30)))}; medians: excess "
                  f"{100 * np.median(a[:, 0]):.0f} % vs ψ_n, {100 * np.median(a[:, 1]):.0f} % vs truth, "
                  f"gain {np.median(a[:, 2]):.1f}×")
    return 0


if __name__ == "__main__":
    sys.exit(main())
