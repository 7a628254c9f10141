"""The changing-rig acceptance (issue 25) on simulated nights: per seed, calibrate a `thermal` (or any)
night with each --rig model asked and report the worst camera's mapping error against the truth at the
night's coldest and warmest frames, its actual/predicted ratio, the clock offsets' errors, and the
adequacy verdict.

    python scripts/rig_accuracy.py --preset thermal --seeds 1,2,3 --rig temperature,constant
    python scripts/rig_accuracy.py --preset thermal-notemp --seeds 1,2,3 --rig auto
    python scripts/rig_accuracy.py --preset thermal --seeds 1,2,3 --rig temperature --pp-drift 0.1

``--pp-drift PX_PER_K`` adds a principal-point drift to the truth of every camera ([+p, −p] px/K, cam3
[−p, +p]), which the calibration's model does not have (rig.py says why it need not).

Prints one line per (seed, model) and a summary per model; --json FILE keeps every number.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import rig_evaluate as rev
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io import results as rj
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim


def one(preset: str, seed: int, rigs: list[str], workdir: Path, pp_drift: float = 0.0) -> list[dict]:
    out_dir = workdir / (f"{preset}-{seed}" + (f"-pp{pp_drift:g}" if pp_drift else ""))
    if not out_dir.exists():
        cfg = sim.load_config(preset)
        if pp_drift:
            for c in cfg["rig"]["camera"]:
                c["principal_point_px_per_k"] = [-pp_drift, pp_drift] if c["id"] == "cam3" else [pp_drift, -pp_drift]
        sim.write_simulation(sim.simulate(cfg, seed=seed), out_dir)
    s = read_session(out_dir)
    rows = []
    for rig in rigs:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = cal.calibrate(s, cal.Options(rig=rig))
        res = rj.results_dict(c)
        m = rev.mapping_at_frames(s, res)
        ends = [k for k in m if k != "middle"]
        worst = {k: max(m[k]["actual_arcsec"].values()) for k in m}
        ratio = {k: [m[k]["actual_arcsec"][c] / m[k]["predicted_arcsec"][c] for c in m[k]["actual_arcsec"]]
                 for k in m}
        ad = res.get("adequacy") or {}
        rows.append({"seed": seed, "rig": rig, "model": (res.get("rig") or {}).get("model", "constant"),
                     "worst_arcsec": worst, "ratios": ratio, "ends": ends,
                     "time_offset_errors_s": rev.time_offset_errors_s(s, res),
                     "verdict": ad.get("verdict"), "seconds": time.perf_counter() - t0})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="thermal")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--rig", default="temperature,constant", help="comma-separated --rig models")
    ap.add_argument("--workdir", help="keep the simulated sessions here (default: a temporary folder)")
    ap.add_argument("--json", help="write every number to this file")
    ap.add_argument("--pp-drift", type=float, default=0.0, metavar="PX_PER_K",
                    help="a principal-point drift in the truth of every camera (px/K)")
    a = ap.parse_args(argv)
    seeds = [int(x) for x in a.seeds.split(",")]
    rigs = a.rig.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        wd = Path(a.workdir) if a.workdir else Path(tmp)
        wd.mkdir(parents=True, exist_ok=True)
        for seed in seeds:
            for r in one(a.preset, seed, rigs, wd, a.pp_drift):
                rows.append(r)
                toff = ", ".join(f"{c} {1e3 * e:+.1f}±{1e3 * s:.1f} ms" for c, (e, s) in r["time_offset_errors_s"].items())
                print(f"seed {seed:3d} --rig {r['rig']:<11} → {r['model']:<11} worst mapping "
                      + ", ".join(f"{k} {v:.3f}″" for k, v in r["worst_arcsec"].items())
                      + f"; actual/predicted at the ends {min(min(r['ratios'][k]) for k in r['ends']):.2f}–"
                        f"{max(max(r['ratios'][k]) for k in r['ends']):.2f}; offsets error {toff or '—'}; "
                        f"verdict {r['verdict']}; {r['seconds']:.1f} s", flush=True)
    for rig in rigs:
        sel = [r for r in rows if r["rig"] == rig]
        ends = np.array([[r["worst_arcsec"][k] for k in r["ends"]] for r in sel])
        ratios = np.concatenate([np.ravel([r["ratios"][k] for k in r["ends"]]) for r in sel])
        offs = [abs(e) for r in sel for e, _ in r["time_offset_errors_s"].values()]
        verdicts = [r["verdict"] for r in sel]
        print(f"--rig {rig}: {len(sel)} seeds; worst mapping at the ends median {np.median(ends):.3f}″, max "
              f"{ends.max():.3f}″; actual/predicted at the ends median {np.median(ratios):.2f} "
              f"(RMS of the normalized errors {np.sqrt(np.mean(ratios ** 2)):.2f}), range {ratios.min():.2f}–"
              f"{ratios.max():.2f}; |offset error| max {1e3 * max(offs) if offs else float('nan'):.1f} ms; verdicts "
              + ", ".join(f"{v} {verdicts.count(v)}" for v in sorted(set(map(str, verdicts)))))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
