#!/usr/bin/env python3
"""Benchmark (issue 27): a whole night with the IMU — 8 h at 200 Hz (5.7 M samples) — read, checked and
preintegrated, and calibrated with the IMU against without, each in its own process (peak RSS its own).

    python scripts/bench_imu_night.py [--hours 8] [--rate-hz 200] [--repeats 3] [--workdir DIR] [--json FILE]

The session is paper-imu (four positions whose turns make R_vf_mf observable, a star frame every 12 s) with
each position stretched so that the night lasts ``--hours`` and the IMU at ``--rate-hz``; simulated once
into the work folder.  Stages, timed in the worker:

* ``read`` — read_session (session.toml, frames, detections, imu.csv with its checks: times increasing,
  values finite, gaps and rate);
* ``preintegrate`` — the gyro increments between consecutive frames (imu.py: what both IMU modes use);
* ``calibrate_imu`` / ``calibrate_no_imu`` — calibrate(session, Options()) and Options(imu=False), the
  session read untimed; alternating, each in its own process: medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def simulate(hours: float, rate_hz: float, out_dir: Path, seed: int = 1) -> Path:
    from factorgraph_cal.simulation import simulate as sim
    if (out_dir / "session.toml").exists():
        return out_dir
    cfg = sim.load_config("paper-imu")
    base = sum(p["duration_s"] for p in cfg["position"]) + cfg["scene"]["turn_s"] * (len(cfg["position"]) - 1)
    scale = hours * 3600.0 / base
    for pos in cfg["position"]:
        pos["duration_s"] *= scale
    cfg["imu"]["rate_hz"] = rate_hz
    t = time.perf_counter()
    sim.write_simulation(sim.simulate(cfg, seed=seed), out_dir)
    print(f"simulated {out_dir} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return out_dir


def worker(stage: str, session_dir: Path) -> dict:
    import warnings

    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.estimation import imu as imu_mod
    from factorgraph_cal.io.session import read_session

    warnings.simplefilter("ignore")
    out = {}
    t = time.perf_counter()
    s = read_session(session_dir)
    out["read_s"] = time.perf_counter() - t
    out["imu_samples"] = len(s.imu.time_utc)
    if stage == "read":
        from factorgraph_cal.estimation.imu_calibration import frame_times_s

        t = time.perf_counter()
        tf = np.sort(frame_times_s(s))
        inc = imu_mod.prefix_increments(s.imu.t_s, s.imu.gyro_rad_s, tf)
        out["preintegrate_s"] = time.perf_counter() - t
        out["intervals"] = len(inc[0])
    else:
        t = time.perf_counter()
        cal.calibrate(s, cal.Options() if stage == "calibrate_imu" else cal.Options(imu=False))
        out["calibrate_s"] = time.perf_counter() - t
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--rate-hz", type=float, default=200.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/fgcal-bench"))
    ap.add_argument("--stages", default="read,calibrate_imu,calibrate_no_imu")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--session", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.session)))
        return
    a.workdir.mkdir(parents=True, exist_ok=True)
    session = simulate(a.hours, a.rate_hz, a.workdir / f"session-imu-{a.hours:g}h-{a.rate_hz:g}hz")
    stages = a.stages.split(",")
    reps = {st: [] for st in stages}
    for r in range(a.repeats):
        for st in stages:  # alternating: the machine's load falls on every stage alike
            p = subprocess.run([sys.executable, __file__, "--worker", st, "--session", str(session)],
                               capture_output=True, text=True, check=True)
            reps[st].append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(st, reps[st][-1], file=sys.stderr)
    summary = {}
    for st, rows in reps.items():
        keys = [k for k in rows[0] if isinstance(rows[0][k], (int, float))]
        summary[st] = {k: statistics.median(row[k] for row in rows) for k in keys}
    if "calibrate_imu" in summary and "calibrate_no_imu" in summary:
        summary["ratio_imu_over_no_imu"] = summary["calibrate_imu"]["calibrate_s"] / summary["calibrate_no_imu"]["calibrate_s"]
    print(json.dumps(summary, indent=1))
    if a.json:
        a.json.write_text(json.dumps({"repeats": reps, "medians": summary}, indent=1))


if __name__ == "__main__":
    main()
