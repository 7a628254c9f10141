"""fgcal compare's acceptance (issue 26) on simulated full nights of one unit (the `paper` preset).

Night A of each pair is `fgcal simulate --preset paper --seed S` (S = FIRST … FIRST+PAIRS−1); night B is
another night of that unit a week later, `fgcal simulate --unit A/truth.toml --config nightb.toml --seed …`
(scene.start_utc 2023-10-10T19:00:00Z: another sky at the same hour, new noise, new factory values and
nominal orientations), with or without a camera turned (`--turn CAM=X,Y,Z`); every night calibrated as
`fgcal calibrate` does (default options, the verdict included); each pair compared as `fgcal compare A B`
does (analysis/compare.py, at the default level p < 0.001 / 3 per camera).

* unchanged: PAIRS pairs → the false-alarm rate (the unit called changed), per camera, and χ²/dof;
* one camera turned by 5″ across its line of sight (cam2 and cam3 in turn, the axis at 36° steps in the
  camera's x–y plane), TURN_PAIRS pairs → changed, that camera only, its turn within 3σ of the truth;
* the turn scanned over --scan magnitudes (″, across the line of sight) and --boresight-scan (about the
  line of sight, z), SCAN_PAIRS pairs each → the fraction of pairs in which the turned camera is found.

    python scripts/compare_study.py                     # 20 + 20 + 5 × 10 + 5 × 10 pairs: 160 nights
    python scripts/compare_study.py --pairs 4 --scan-pairs 2 --scan 0.5 --boresight-scan 3   # a smoke run

Nights are kept in --work (default /tmp/compare-study) and reused when run again; --jobs processes
(default 2). Prints the tables of docs/compare.md; --json FILE keeps every pair's numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import time
import warnings
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import compare as cmp
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation.detections import RESIDUALS_FILE, residual_table
from factorgraph_cal.io import results as rj
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.simulation.unit import move_cameras, unit_config

NIGHT_B = '[scene]\nname = "paper-night-b"\nstart_utc = "2023-10-10T19:00:00Z"\n'


def night(job: tuple) -> tuple[str, float]:
    """Simulate (``unit``: None for night A) and calibrate one night into WORK/<name>, WORK/<name>-cal;
    a night already calibrated is kept."""
    work, name, seed, unit, turn, config = job
    work = Path(work)
    out = work / f"{name}-cal"
    if (out / "results.json").is_file():
        return name, 0.0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = sim.load_config("paper", Path(config) if config else None)
        if unit is not None:
            cfg = move_cameras(unit_config(cfg, Path(unit)), turn or {})
        sdir = work / name
        if not (sdir / "truth.toml").is_file():
            sim.write_simulation(sim.simulate(cfg, seed=seed), sdir)
        s = read_session(sdir)
        c = cal.calibrate(s, cal.Options())
        files = rj.calibration_files(c)
        files[RESIDUALS_FILE] = residual_table(s, c).to_csv()
        rj.write_outputs(out, files)
    return name, time.perf_counter() - t0


def _turn(magnitude: float, k: int, axis: str) -> tuple:
    if axis == "z":
        return (0.0, 0.0, magnitude)
    a = math.radians(36.0 * k)  # across the line of sight, the direction stepping round the x–y plane
    return (magnitude * math.cos(a), magnitude * math.sin(a), 0.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=20, help="unchanged pairs (default 20)")
    ap.add_argument("--scan-pairs", type=int, default=10, help="pairs per turn magnitude (default 10)")
    ap.add_argument("--turn", type=float, default=5.0, help="the acceptance's turn (″, default 5)")
    ap.add_argument("--scan", default="0.2,0.3,0.5,0.7,1", help="turns across the line of sight (″)")
    ap.add_argument("--boresight-scan", default="1,2,3,5,7", help="turns about the line of sight (″)")
    ap.add_argument("--turn-pairs", type=int, default=20, help="pairs with the acceptance's turn (default 20)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/compare-study"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    (work / "nightb.toml").write_text(NIGHT_B)
    nb = str(work / "nightb.toml")
    n_a = max(args.pairs, args.scan_pairs, args.turn_pairs)
    seeds = [args.first_seed + k for k in range(n_a)]
    a_jobs = [(str(work), f"A{s}", s, None, None, None) for s in seeds]
    pairs = []  # (kind, magnitude, A name, B name, turned camera, turn ″)
    b_jobs = []
    for k, s in enumerate(seeds[:args.pairs]):
        b_jobs.append((str(work), f"B{s}", 1000 + s, str(work / f"A{s}" / "truth.toml"), None, nb))
        pairs.append(("unchanged", 0.0, f"A{s}", f"B{s}", None, None))
    scans = [("across", args.turn, "xy")] + [("across", float(m), "xy") for m in args.scan.split(",") if m] + \
            [("boresight", float(m), "z") for m in args.boresight_scan.split(",") if m]
    for i, (kind, m, axis) in enumerate(scans):
        for k, s in enumerate(seeds[:args.turn_pairs if i == 0 else args.scan_pairs]):
            cid = "cam2" if k % 2 == 0 else "cam3"
            w = _turn(m, k, axis)
            name = f"T{kind[0]}{m:g}-{s}"
            seed = 10000 + 2000 * (axis == "z") + 100 * round(10 * m) + s  # one per (axis, turn, pair)
            b_jobs.append((str(work), name, seed, str(work / f"A{s}" / "truth.toml"), {cid: w}, nb))
            pairs.append((kind if not (i == 0) else "acceptance", m, f"A{s}", name, cid, w))
    print(f"{len(a_jobs) + len(b_jobs)} nights in {work} ({args.jobs} processes)", flush=True)
    times = []
    with mp.get_context("fork").Pool(args.jobs) as pool:
        for jobs in (a_jobs, b_jobs):
            for name, sec in pool.imap_unordered(night, jobs):
                if sec:
                    times.append(sec)
    print(f"nights ready: {len(times)} simulated and calibrated now, median {np.median(times) if times else 0:.1f} s "
          "each", flush=True)
    rows = []
    for kind, m, a, b, cid, w in pairs:
        r = cmp.compare([cmp.read_night(work / f"{a}-cal" / "results.json"),
                         cmp.read_night(work / f"{b}-cal" / "results.json")])
        cams = {c["id"]: c for c in r["cameras"]}
        row = {"kind": kind, "magnitude_arcsec": m, "a": a, "b": b, "camera": cid, "turn_arcsec": w,
               "changed": r["changed"], "changed_cameras": [c for c in cams if cams[c]["changed"]],
               "all_cameras_p": r["all_cameras"]["p_value"], "reference_cameras": r["reference_cameras"],
               "alternatives": r["alternatives"],
               "cameras": {c: {k: cams[c][k] for k in ("chi2", "dof", "p_value", "mapping_difference_rms_arcsec",
                                                       "mapping_difference_sigma_arcsec", "turn_rad",
                                                       "turn_sigma_rad", "rotation_difference_rad",
                                                       "rotation_difference_sigma_rad")} for c in cams}}
        if cid is not None:
            c = cams[cid]
            est = np.array(c["turn_rad"]) / ARCSEC_RAD
            sig = np.array(c["turn_sigma_rad"]) / ARCSEC_RAD
            rot = np.array(c["rotation_difference_rad"]) / ARCSEC_RAD
            rsig = np.array(c["rotation_difference_sigma_rad"]) / ARCSEC_RAD
            undecided = {x for a in r["alternatives"] for x in [a["left_out"], *a["as_well"]]}
            row.update(found=cid in row["changed_cameras"], only=row["changed_cameras"] == [cid],
                       named_or_undecided=cid in row["changed_cameras"] or cid in undecided,
                       turn_within_3sigma=bool(np.all(np.abs(est - np.array(w)) <= 3 * sig)),
                       turn_error_sigma=[float(x) for x in (est - np.array(w)) / sig],
                       rotation_within_3sigma=bool(np.all(np.abs(rot - np.array(w)) <= 3 * rsig)),
                       turn_sigma_arcsec=[float(x) for x in sig])
        rows.append(row)
    _report(rows, work)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"\n{time.perf_counter() - t_start:.0f} s in all")
    return 0


def _report(rows, work) -> None:
    un = [r for r in rows if r["kind"] == "unchanged"]
    maps = [c.get("mapping_sigma_arcsec") for n in {r["a"] for r in rows} | {r["b"] for r in rows}
            for c in rj.read_results(work / f"{n}-cal" / "results.json")["cameras"]]
    print(f"\nmapping σ of the nights (results.json, per camera): median {np.median(maps):.3f}″, "
          f"{np.min(maps):.3f}–{np.max(maps):.3f}″")
    if un:
        n = len(un)
        fa = sum(r["changed"] for r in un)
        print(f"\n### Unchanged: {n} pairs\n")
        print("| | value |\n|---|---|")
        print(f"| the unit called changed (false alarms) | {fa} of {n} ({100 * fa / n:.0f} %) |")
        print(f"| the all-cameras test below 0.001 | {sum(r['all_cameras_p'] < 1e-3 for r in un)} of {n} |")
        for cid in un[0]["cameras"]:
            x = [r["cameras"][cid] for r in un]
            ratio = [c["mapping_difference_rms_arcsec"] / c["mapping_difference_sigma_arcsec"] for c in x]
            print(f"| {cid}: changed; mean χ²/dof; p < 0.05; RMS/σ median; σ median | "
                  f"{sum(cid in r['changed_cameras'] for r in un)}; {np.mean([c['chi2'] for c in x]) / np.mean([c['dof'] for c in x]):.2f}; "
                  f"{sum(c['p_value'] < 0.05 for c in x)} of {n}; {np.median(ratio):.2f}; "
                  f"{np.median([c['mapping_difference_sigma_arcsec'] for c in x]):.3f}″ |")
    acc = [r for r in rows if r["kind"] == "acceptance"]
    if acc:
        n = len(acc)
        m = acc[0]["magnitude_arcsec"]
        print(f"\n### One camera turned by {m:g}″ across its line of sight: {n} pairs\n")
        print("| | value |\n|---|---|")
        print(f"| the unit changed | {sum(r['changed'] for r in acc)} of {n} |")
        print(f"| the turned camera changed, and no other | {sum(r['only'] for r in acc)} of {n} |")
        print(f"| its turn (from the mapping) within 3σ of the truth on every axis | "
              f"{sum(r['turn_within_3sigma'] for r in acc)} of {n} |")
        err = np.array([r["turn_error_sigma"] for r in acc])
        print(f"| its turn's error / σ, RMS per axis x, y, z | {', '.join(f'{v:.2f}' for v in np.sqrt(np.mean(err ** 2, axis=0)))} |")
        sig = np.array([r["turn_sigma_arcsec"] for r in acc])
        print(f"| its turn's σ, median x, y, z | {', '.join(f'{v:.2f}″' for v in np.median(sig, axis=0))} |")
        print(f"| Log(R_Aᵀ R_B) within 3σ of the truth | {sum(r['rotation_within_3sigma'] for r in acc)} of {n} |")
    for kind, title in (("across", "across the line of sight"), ("boresight", "about the line of sight (z)")):
        sc = [r for r in rows if r["kind"] == kind]
        if not sc:
            continue
        print(f"\n### Turn scan {title}\n")
        print("| turn | pairs | the unit changed | the turned camera named | it alone | named or undecided | "
              "its turn within 3σ | the turn's σ, median |")
        print("|---|---|---|---|---|---|---|---|")
        for m in sorted({r["magnitude_arcsec"] for r in sc}):
            x = [r for r in sc if r["magnitude_arcsec"] == m]
            sig = np.median([np.linalg.norm(r["turn_sigma_arcsec"][:2]) / math.sqrt(2) if kind == "across"
                             else r["turn_sigma_arcsec"][2] for r in x])
            pct = lambda key: f"{sum(r[key] for r in x)} ({100 * sum(r[key] for r in x) / len(x):.0f} %)"
            print(f"| {m:g}″ | {len(x)} | {pct('changed')} | {pct('found')} | {sum(r['only'] for r in x)} | "
                  f"{pct('named_or_undecided')} | {sum(r['turn_within_3sigma'] for r in x)} | {sig:.2f}″ |")


if __name__ == "__main__":
    raise SystemExit(main())
