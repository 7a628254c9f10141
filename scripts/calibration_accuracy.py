#!/usr/bin/env python3
"""Calibration accuracy over many simulated sessions with known truth (markdown table).

    python scripts/calibration_accuracy.py [--seeds 20] [--preset paper] [--config FILE]
        [--mode joint] [--model full] [--fix-intrinsics] [--no-robust] [--no-image-motion]
        [--set noise.wrong_id_fraction=0.02 ...] [--json FILE]

For each seed: simulate, calibrate, and compare the raster → VF mapping of every
camera with the truth after one common rotation (factorgraph_cal.analysis.evaluate): the
actual RMS error over the sensor, the error predicted by the joint covariance, and
their ratio; with --fix-intrinsics on sessions whose factory intrinsics are the
truth (scene.factory_values = "truth"), also each rotation error in units of its σ.
Each seed is one ``factorgraph_cal.analysis.montecarlo.run_seed`` job, run here one after
the other; ``fgcal montecarlo`` runs the same jobs in parallel and adds per-parameter
ratios and the NEES.
"""

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.analysis import montecarlo as mc
from factorgraph_cal.simulation import simulate as sim

set_key = mc.set_key  # --set a.b=value, as fgcal montecarlo --set


def run_one(cfg, seed, options):
    """One seed through ``montecarlo.run_seed`` (the same job as ``fgcal montecarlo``)."""
    r = mc.run_seed(cfg, seed, options)
    if r["status"] != "ok":
        sys.exit(f"seed {seed}: {r['error']}")
    cams = r["cameras"]
    rot_z = {cid: [c["errors"][a] / c["sigmas"][a] for a in ("rot_x", "rot_y", "rot_z")]
             for cid, c in cams.items() if "rot_x" in c["errors"]}
    return {"seed": seed, "actual_arcsec": {cid: c["mapping_actual_arcsec"] for cid, c in cams.items()},
            "predicted_arcsec": {cid: c["mapping_predicted_arcsec"] for cid, c in cams.items()},
            "rotation_error_sigmas": rot_z, "sigma0": r["sigma0"],
            "image_motion_sigma_arcsec": r["image_motion_sigma_arcsec"], "n_outliers": r["n_outliers"],
            "n_observations": r["n_observations"], "seconds": r["seconds"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--config", type=Path)
    ap.add_argument("--mode", default="joint")
    ap.add_argument("--model", default="full")
    ap.add_argument("--fix-intrinsics", action="store_true")
    ap.add_argument("--no-robust", action="store_true")
    ap.add_argument("--no-image-motion", action="store_true")
    ap.add_argument("--set", action="append", default=[], help="override a config key: a.b=value")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    cfg = sim.load_config(args.preset, args.config)
    for a in args.set:
        set_key(cfg, a)
    options = cal.Options(mode=args.mode, model=args.model, fix_intrinsics=args.fix_intrinsics,
                          robust=not args.no_robust, image_motion=not args.no_image_motion)
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        rows.append(run_one(cfg, seed, options))
        r = rows[-1]
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.3f}″/{r['predicted_arcsec'][k]:.3f}″"
                                           for k, v in r["actual_arcsec"].items())
              + f"  ({r['seconds']:.1f} s)", file=sys.stderr)
    cams = list(rows[0]["actual_arcsec"])
    print(f"{args.seeds} seeds of preset {args.preset!r} {' '.join(args.set)}; mode {args.mode}, model {args.model}"
          f"{', fixed intrinsics' if args.fix_intrinsics else ''}{', no robust loss' if args.no_robust else ''}"
          f"{', no image-motion model' if args.no_image_motion else ''}\n")
    print("| camera | actual mapping RMS (″), mean | max | predicted (″), mean | RMS of actual/predicted |"
          + (" rotation error within 3σ |" if args.fix_intrinsics else ""))
    print("|---|---|---|---|---|" + ("---|" if args.fix_intrinsics else ""))
    for cid in cams:
        act = np.array([r["actual_arcsec"][cid] for r in rows])
        pre = np.array([r["predicted_arcsec"][cid] for r in rows])
        line = (f"| {cid} | {act.mean():.3f} | {act.max():.3f} | {pre.mean():.3f} | "
                f"{np.sqrt(np.mean((act / pre) ** 2)):.2f} |")
        if args.fix_intrinsics:
            z = [np.max(np.abs(r["rotation_error_sigmas"][cid])) for r in rows if cid in r["rotation_error_sigmas"]]
            line += f" {sum(v <= 3 for v in z)}/{len(z)} |" if z else " reference |"
        print(line)
    print(f"\nmedian time per calibration {statistics.median(r['seconds'] for r in rows):.1f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
