"""Joint against two-stage IMU alignment on simulated nights (issue 19's acceptance "joint and two-stage
agree within their combined sigmas"): per seed, R_vf_mf of both modes against the truth (as is: VF's own
offset included, which the covariance describes; and with VF's offset D removed), their σ, the
difference over the combined σ, the gyro bias's normalized error, and the time of each calibration.

    python scripts/imu_modes.py --seeds 1,2,3,4,5,6,7,8,9,10 [--preset paper-imu] [--seconds 396] [--no-accel]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim


def vf_offset(frames, truth_frames) -> np.ndarray:
    """D = argmin Σ_f |R_true,f D − R_est,f| (the estimated VF's constant offset from the true VF)."""
    tf = {f.frame: f.R_enu_vf for f in truth_frames}
    U, _, Vt = np.linalg.svd(sum(tf[f].T @ R for f, R, _ in frames))
    return U @ Vt


def run(seed: int, preset: str, seconds: float | None, work: Path) -> dict:
    cfg = sim.load_config(preset)
    if seconds is not None:
        for p in cfg["position"]:
            p["duration_s"] = seconds
    s = read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), work / f"s{seed}"))
    truth = s.truth.extra["imu"]
    R_true, b_true = np.array(truth["rotation_vf_mf"]), np.array(truth["gyro_bias_rad_s"])
    out = {}
    for mode in ("joint", "two-stage"):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = cal.calibrate(s, cal.Options(imu_mode=mode))
        im = c.imu
        R = np.array(im["rotation_vf_mf"])
        sig = np.sqrt(np.diag(np.array(im["rotation_covariance_rad2"])))
        D = vf_offset(c.frames, s.truth.frames)
        out[mode] = {"R": R, "sigma": sig, "err": ro.log_so3(R.T @ R_true), "err_D": ro.log_so3(R.T @ D.T @ R_true),
                     "bias_z": (np.array(im["gyro_bias_rad_s"]) - b_true) / np.array(im["gyro_bias_sigma_rad_s"]),
                     "seconds": time.perf_counter() - t0}
    j, t = out["joint"], out["two-stage"]
    out["diff_over_sigma"] = ro.log_so3(j["R"].T @ t["R"]) / np.hypot(j["sigma"], t["sigma"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="2,3,4,5,6")
    ap.add_argument("--preset", default="paper-imu")
    ap.add_argument("--seconds", type=float, help="every position's duration (default: the preset's)")
    ap.add_argument("--no-accel", action="store_true",
                    help="leave the accelerometers out of the joint mode (as the two-stage mode does)")
    a = ap.parse_args()
    if a.no_accel:
        from factorgraph_cal.estimation import imu_accel
        imu_accel.accel_configured = lambda config: False  # noqa: E731 (the joint mode's switch for them)
    seeds = [int(x) for x in a.seeds.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            r = run(seed, a.preset, a.seconds, Path(tmp))
            rows.append(r)
            f = lambda v: ", ".join(f"{x:+.2f}" for x in v)  # noqa: E731
            for mode in ("joint", "two-stage"):
                m = r[mode]
                print(f"seed {seed} {mode:9s}: error as is ({f(m['err'] / ARCSEC_RAD)})″, D removed "
                      f"({f(m['err_D'] / ARCSEC_RAD)})″, σ ({f(m['sigma'] / ARCSEC_RAD)})″, bias e/σ ({f(m['bias_z'])}), "
                      f"{m['seconds']:.1f} s")
            print(f"seed {seed} joint − two-stage over the combined σ: ({f(r['diff_over_sigma'])})")
    for mode in ("joint", "two-stage"):
        e = np.array([r[mode]["err"] for r in rows])
        s = np.array([r[mode]["sigma"] for r in rows])
        print(f"{mode:9s} over {len(rows)} seeds: actual/predicted RMS per MF axis "
              + ", ".join(f"{x:.2f}" for x in np.sqrt(np.mean(e ** 2, 0)) / np.sqrt(np.mean(s ** 2, 0)))
              + "; median σ (″) " + ", ".join(f"{x:.2f}" for x in np.median(s, 0) / ARCSEC_RAD)
              + "; RMS error with D removed (″) " + ", ".join(
                  f"{x:.2f}" for x in np.sqrt(np.mean(np.array([r[mode]["err_D"] for r in rows]) ** 2, 0)) / ARCSEC_RAD)
              + f"; median time {np.median([r[mode]['seconds'] for r in rows]):.1f} s")
    d = np.abs(np.array([r["diff_over_sigma"] for r in rows]))
    print(f"largest |joint − two-stage| / combined σ: {d.max():.2f} (agreement: all < 3)")


if __name__ == "__main__":
    main()
