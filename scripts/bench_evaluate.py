#!/usr/bin/env python3
"""Micro-benchmark of the fast path's measurement equation (issue 17): ``StarArrays._evaluate`` of this
tree against the one of an old commit, on the same synthetic problem, in one process.

    python scripts/bench_evaluate.py [--old e2d5350] [--frames 5000] [--stars 15] [--repeats 30]

The problem: N frames × 3 cameras × k stars, F = 106 mm, 6.9 µm, 2048², random attitudes, stars drawn
on the sensor and carried to ENU through the camera model.  The old ``estimation/stars.py`` is read
with ``git show REV:…`` and imported beside the new one (it needs only ``estimation.graph``).  Prints
the median time of each mode (residuals only; Jacobians whitened into X, with and without image
motion), the new/old ratio, and the largest difference of the outputs (px, relative to the column).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from factorgraph_cal.estimation import graph as gr  # noqa: E402
from factorgraph_cal.estimation import stars as new_stars  # noqa: E402
from factorgraph_cal.estimation.factors import StarBlock  # noqa: E402
from factorgraph_cal.geometry import camera as cm  # noqa: E402
from factorgraph_cal.geometry import rotations as ro  # noqa: E402


def old_module(rev: str):
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:factorgraph_cal/estimation/stars.py"],
                          check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "old_stars.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("old_stars", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def synthetic_problem(n_frames: int, k: int, rng) -> tuple[gr.Problem, np.ndarray, np.ndarray]:
    p = np.array([[106.0, 1024.3, 1022.7, 0.004, 0.2], [105.8, 1020.1, 1030.4, -0.002, 0.1],
                  [106.2, 1027.9, 1019.5, 0.001, -0.3]])
    a_mm = 6.9e-3
    R_vf_cam = np.array([np.eye(3), ro.matrix_from_ypr_deg([120, 25, 0]), ro.matrix_from_ypr_deg([240, 25, 0])])
    R_enu_vf = np.array([ro.exp_so3(rng.normal(size=3)) for _ in range(n_frames)])
    blocks = {}
    for n in range(n_frames):
        for i in range(3):
            x, y = rng.uniform(-0.5, 2047.5, k), rng.uniform(-0.5, 2047.5, k)
            s_cam = cm.CAMERA_MODEL.raster_to_direction(x, y, p[i], a_mm)
            s_enu = s_cam @ (R_enu_vf[n] @ R_vf_cam[i]).T
            blocks[(n, i)] = StarBlock(x + rng.normal(0, 0.1, k), y + rng.normal(0, 0.1, k), s_enu,
                                       np.full(k, 0.1), a_mm)
    problem = gr.Problem(camera_ids=("a", "b", "c"), reference=0, frame_numbers=np.arange(n_frames), blocks=blocks,
                         block_rows={}, pixel_size_mm=np.full(3, a_mm), prior_p=p,
                         prior_p_sigma=np.tile([0.1, 1.0, 1.0, 0.01, 0.1], (3, 1)), nominal_R_vf_cam=R_vf_cam,
                         nominal_sigma_rad=np.full(3, 0.01), sensor_px=np.tile([2048, 2048], (3, 1)))
    return problem, R_enu_vf, R_vf_cam


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", default="e2d5350")
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--stars", type=int, default=15, help="stars per (frame, camera)")
    ap.add_argument("--repeats", type=int, default=30)
    a = ap.parse_args()
    rng = np.random.default_rng(1)
    problem, R_enu_vf, R_vf_cam = synthetic_problem(a.frames, a.stars, rng)
    old = old_module(a.old)
    sa_new, sa_old = new_stars.StarArrays(problem), old.StarArrays(problem)
    p = problem.prior_p + rng.normal(0, 1e-3, problem.prior_p.shape)
    t_rad = rng.normal(0, 1e-5, (len(problem.blocks), 2))
    R_perturbed = R_enu_vf @ new_stars.exp_so3_batch(rng.normal(0, 1e-4, (a.frames, 3)))
    w = sa_new.whitening()
    print(f"{len(sa_new)} stars, {a.frames} frames × 3 cameras; median of {a.repeats} (ms)")
    print(f"{'mode':<26}{'old':>9}{'new':>9}{'new/old':>9}   max |Δ| / max |·|")
    for mode in ("residuals", "jacobians", "jacobians+image motion"):
        t = t_rad if mode.endswith("motion") else None
        nl = 5 if t is not None else 3
        outs, times = {}, {"old": [], "new": []}
        for _ in range(a.repeats):
            for name, sa, mod in (("old", sa_old, old), ("new", sa_new, new_stars)):
                st = mod.State(R_perturbed, R_vf_cam, p, t)
                X = None if mode == "residuals" else np.empty((len(sa), 2, nl + 9))
                t0 = time.perf_counter()
                e = sa._evaluate(st, X, None if X is None else w)
                times[name].append(time.perf_counter() - t0)
                outs[name] = e if X is None else X
        med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
        d = np.abs(outs["new"] - outs["old"])
        scale = np.max(np.abs(outs["old"]), axis=tuple(range(outs["old"].ndim - 1)))
        rel = float(np.max(np.max(d, axis=tuple(range(d.ndim - 1))) / np.where(scale > 0, scale, 1.0)))
        print(f"{mode:<26}{med['old']:9.2f}{med['new']:9.2f}{med['new'] / med['old']:9.3f}   {rel:.2e}")


if __name__ == "__main__":
    main()
