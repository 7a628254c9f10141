#!/usr/bin/env python3
"""Benchmark (issue 9): our solve against the seed's dense Gauss–Newton and scipy's sparse TRF.

    python scripts/bench.py [--sizes 100,600,5000,20000] [--repeats 3] [--json FILE]

For each size N a synthetic session is simulated (the paper preset with N frames one second
apart, three cameras, Hp ≤ 6.6: ≈ 45 identified stars per frame, no misidentifications) and
written to disk.  The common problem is the least-squares calibration graph of method.md §5:
per-frame attitudes, the non-reference cameras' orientations, all intrinsics, the intrinsics and
orientation priors, centroid sigma 0.1 px, no robust loss and no image-motion variables (the two
baselines have neither).  Every method starts from the same Wahba initial values and stops at
the same threshold: the largest correction, as its effect on a direction, below 1e-9 rad
(or a relative error decrease below 1e-12).

Methods, each repeat in its own subprocess (peak RSS is that process's own, imports included):

* ``seed_dense_gn`` — the seed's method: dense Gauss–Newton, forward-difference Jacobian column
  by column over all parameters, normal equations; sizes whose estimate exceeds 10 minutes (or
  the machine's memory) are skipped and the estimate is printed;
* ``scipy_trf_sparse`` — ``scipy.optimize.least_squares(method="trf")`` with ``jac_sparsity``
  (finite differences grouped by the sparsity), ``tr_options=dict(atol=1e-12, btol=1e-12)``,
  the same vectorized residual as ours, ``x_scale`` in rad on a direction;
* ``ours_solve`` — batched.py's LM on the problem (graph arrays, solve, back to gtsam.Values);
  its ``covariance_seconds`` is the marginal covariance at the solution, timed separately;
* ``ours_end_to_end`` — read the session from disk, astrometry, problem, initial values, fit,
  covariances (``calibrate(session, Options(robust=False, image_motion=False))``, the same
  least-squares problem; fit() also re-estimates the noise scale, one more short solve);
* ``ours_end_to_end_robust`` (extra) — the same with the default options: Huber IRLS, image
  motion with σ_c and the noise scale by variance components.

Extra factor families (issue 17; ``--methods ours_fit,ours_fit_family,ours_fit_family_reference``):

* ``ours_fit`` — the estimator (estimator.fit, least squares, no image motion) on the problem;
* ``ours_fit_family`` — the same with a factor family linking consecutive frames
  (families.RelativeRotationFamily: a second sensor's attitude increments between consecutive
  frames, 2″ noise, its mounting R_vf_mf unknown; the increments are made from the Wahba initial
  attitudes, so they agree with the stars to their noise) on the fast path;
* ``ours_fit_family_reference`` — the same on the reference path (one CustomFactor per (frame,
  camera), GTSAM's LM and Marginals); its solution is compared with ``ours_fit_family``'s.

The IMU (issue 19; ``--imu [--imu-scales 1,4]``, instead of the sizes): ``paper-imu`` (100 Hz, 4 × 396 s) and
with every position × 4 (seed 1); ``calibrate`` (the session read untimed) with the IMU (``Options()``) and
without (``Options(imu=False)``), alternating in one run, each in its own process: medians and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ARCSEC_RAD = np.pi / (180 * 3600)
TOL_RAD = 1e-9
REL_TOL = 1e-12
SEED_LIMIT_S = 600.0
METHODS = ["seed_dense_gn", "scipy_trf_sparse", "ours_solve", "ours_end_to_end", "ours_end_to_end_robust"]
FAMILY_METHODS = ["ours_fit", "ours_fit_family", "ours_fit_family_reference"]
IMU_METHODS = ["ours_calibrate_imu", "ours_calibrate_no_imu"]


# ============================================================================ the common problem


def simulate_session(n_frames: int, out_dir: Path, mag_limit: float, seed: int = 1) -> Path:
    lock = out_dir.with_name(out_dir.name + ".lock")  # another process is writing this session
    while lock.exists():
        time.sleep(5)
    if (out_dir / "session.toml").exists():
        (out_dir / "truth.toml").unlink(missing_ok=True)
        return out_dir
    return write_synthetic_session(n_frames, out_dir, mag_limit, seed)


def write_synthetic_session(n_frames: int, out_dir: Path, mag_limit: float, seed: int = 1) -> Path:
    from factorgraph_cal.simulation import simulate as sim
    cfg = sim.load_config("paper")
    cfg["scene"]["frame_period_s"] = 1.0
    cfg["scene"]["turn_s"] = 1.0  # the next position starts one period later (frame numbers stay unique)
    cfg["scene"]["mag_limit"] = mag_limit
    cfg["noise"]["wrong_id_fraction"] = 0.0
    # three positions (the preset's) up to 6000 frames; beyond, positions of ≤ 2000 frames cycling through
    # the preset's three (the simulator's candidate search grows with a position's duration squared)
    n_pos = max(3, -(-n_frames // 2000))
    base = cfg["position"]
    cfg["position"] = [dict(base[k % 3]) for k in range(n_pos)]
    per = [n_frames // n_pos + (1 if k < n_frames % n_pos else 0) for k in range(n_pos)]
    for pos, n in zip(cfg["position"], per):
        pos["duration_s"] = float(n - 1)
    sim.write_simulation(sim.simulate(cfg, seed=seed), out_dir)
    (out_dir / "truth.toml").unlink()  # the simulator's truth is no part of a recorded session
    return out_dir


def simulate_imu_session(scale: float, out_dir: Path, seed: int = 1) -> Path:
    """paper-imu with every position's duration × ``scale`` (the turns and the rate as the preset's)."""
    from factorgraph_cal.simulation import simulate as sim
    if not (out_dir / "session.toml").exists():
        cfg = sim.load_config("paper-imu")
        for pos in cfg["position"]:
            pos["duration_s"] *= scale
        sim.write_simulation(sim.simulate(cfg, seed=seed), out_dir)  # truth.toml kept: read untimed
    return out_dir


def run_calibrate_imu(session_dir: Path, imu: bool):
    """``calibrate`` of an IMU session with the IMU or without it (default options otherwise)."""
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.io.session import read_session
    s = read_session(session_dir)
    t0 = time.perf_counter()
    c = cal.calibrate(s, cal.Options(imu=imu))
    seconds = time.perf_counter() - t0
    assert (c.imu is not None) == imu
    return dict(seconds=seconds, iterations=c.iterations, n_frames=len(c.frames), n_obs=c.n_observations,
                n_gyro=len(s.imu)), dict(R_enu_vf=np.array([R for _, R, _ in c.frames]))


def imu_main(a, env) -> int:
    """The IMU case: per scale, both methods alternating ``a.repeats`` times; medians, ratio (the issue: ≤ 3×)."""
    rows, lines = [], []
    for scale in [float(x) for x in a.imu_scales.split(",")]:
        reps = {m: [] for m in IMU_METHODS}
        session_dir = simulate_imu_session(scale, a.workdir / f"session-paper-imu-x{scale:g}")
        for r in range(a.repeats):
            for m in IMU_METHODS:
                reps[m].append(run_method(m, a.workdir / "none.pkl", session_dir, a.workdir / f"sol-{m}.npz", env))
                print(f"  paper-imu × {scale:g} {m} repeat {r + 1}: {reps[m][-1]['seconds']:.3f} s, "
                      f"{reps[m][-1]['peak_rss_mb']:.0f} MB", flush=True)
        med = {m: statistics.median(x["seconds"] for x in reps[m]) for m in IMU_METHODS}
        first, ratio = reps[IMU_METHODS[0]][0], med["ours_calibrate_imu"] / med["ours_calibrate_no_imu"]
        rows += [dict(reps[m][0], method=m, scale=scale, seconds=med[m], seconds_all=[x["seconds"] for x in reps[m]],
                      peak_rss_mb=max(x["peak_rss_mb"] for x in reps[m]), ratio_imu_vs_no_imu=ratio) for m in IMU_METHODS]
        lines.append(f"| paper-imu, positions × {scale:g} | {first['n_frames']} | {first['n_obs']} | {first['n_gyro']} | "
                     f"{med['ours_calibrate_imu']:.2f} s | {med['ours_calibrate_no_imu']:.2f} s | {ratio:.2f}× "
                     f"({'within' if ratio <= 3 else 'outside'} ≤ 3×) |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    print(f"\n`calibrate` with the IMU against without it, median of {a.repeats} (each in its own process)\n"
          "| session | frames | observations | gyro samples | with IMU | without | ratio |\n|---|---|---|---|---|---|---|\n"
          + "\n".join(lines))
    return 0


def build_case(session_dir: Path, case_file: Path) -> dict:
    """The least-squares problem and its Wahba initial values, pickled for the workers."""
    from factorgraph_cal.sky import astrometry as am
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.io.session import read_session
    if case_file.exists():
        with open(case_file, "rb") as fh:
            return pickle.load(fh)
    s = read_session(session_dir)
    problem, _ = cal.build_problem(s, am.session_star_directions(s, "full", None))
    gopt = gr.GraphOptions(True, None, None)
    v = gr.initial_values(problem, gopt)
    init = dict(R_enu_vf=np.array([v.atRot3(gr.A(n)).matrix() for n in range(problem.n_frames)]),
                R_vf_cam=np.array([np.eye(3) if i == problem.reference else v.atRot3(gr.C(i)).matrix()
                                   for i in range(problem.n_cameras)]),
                p=np.array([v.atVector(gr.K(i)) for i in range(problem.n_cameras)]))
    case = dict(problem=problem, init=init, n_obs=problem.n_stars(), n_frames=problem.n_frames)
    with open(case_file, "wb") as fh:
        pickle.dump(case, fh)
    return case


class Packing:
    """x = [δa_n (3N, R_enu_vf = R0 Exp(δa)), δc_i (3 per non-reference camera), p_i (5 per camera)]."""

    def __init__(self, problem, init):
        from factorgraph_cal.estimation import graph as gr
        self.problem, self.init = problem, init
        N, I = problem.n_frames, problem.n_cameras
        self.nonref = [i for i in range(I) if i != problem.reference]
        self.off_c = 3 * N
        self.off_p = 3 * N + 3 * len(self.nonref)
        self.M = self.off_p + 5 * I
        self.scale = np.ones(self.M)
        for i in range(I):
            self.scale[self.off_p + 5 * i:self.off_p + 5 * i + 5] = gr.key_scale_rad(problem, gr.K(i), 5)

    def x0(self):
        x = np.zeros(self.M)
        x[self.off_p:] = self.init["p"].ravel()
        return x

    def state(self, x):
        from factorgraph_cal.estimation import batched as bt
        N = self.problem.n_frames
        Rf = self.init["R_enu_vf"] @ bt.exp_so3_batch(x[:3 * N].reshape(N, 3))
        Rc = self.init["R_vf_cam"].copy()
        for k, i in enumerate(self.nonref):
            Rc[i] = Rc[i] @ bt.exp_so3_batch(x[None, self.off_c + 3 * k:self.off_c + 3 * k + 3])[0]
        p = x[self.off_p:].reshape(-1, 5).copy()
        return bt.State(Rf, Rc, p, None)


def make_residual(problem, init):
    """The whitened residual vector of the common problem: stars (batched.py), intrinsics priors,
    orientation priors (as GTSAM's PriorFactor: Log(R_nominalᵀ R)/σ)."""
    from factorgraph_cal.estimation import batched as bt
    from factorgraph_cal.geometry import rotations as ro
    from factorgraph_cal.estimation.graph import _MIN_PRIOR_SIGMA
    pk = Packing(problem, init)
    stars = bt.StarArrays(problem)
    w = stars.whitening()
    sig_p = np.maximum(problem.prior_p_sigma, _MIN_PRIOR_SIGMA)

    def fun(x):
        st = pk.state(x)
        e, _ = stars.evaluate(st)
        r_star = (e * w[:, None]).ravel()
        r_p = ((st.p - problem.prior_p) / sig_p).ravel()
        r_c = [ro.log_so3(problem.nominal_R_vf_cam[i].T @ st.R_vf_cam[i]) / problem.nominal_sigma_rad[i]
               for i in pk.nonref]
        return np.concatenate([r_star, r_p] + r_c)
    return pk, stars, fun


def solution_of(st) -> dict:
    return dict(R_enu_vf=st.R_enu_vf, R_vf_cam=st.R_vf_cam, p=st.p)


# ============================================================================ methods (in a worker)


def run_ours_solve(case):
    import gtsam

    from factorgraph_cal.estimation import batched as bt
    from factorgraph_cal.estimation import graph as gr
    problem, init = case["problem"], case["init"]
    gopt = gr.GraphOptions(True, None, None)
    t0 = time.perf_counter()
    fg = bt.FastStarGraph(problem, gopt)
    st0 = bt.State(init["R_enu_vf"].copy(), init["R_vf_cam"].copy(), init["p"].copy(), None)
    res = bt.levenberg_marquardt_fast(fg, st0, tol_rad=TOL_RAD, rel_tol=REL_TOL)
    values = fg.values_from_state(res.state)
    seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    fg.covariances(res.linearization)  # at the solution, from its linearization (no further pass)
    cov_s = time.perf_counter() - t1
    assert isinstance(values, gtsam.Values) and res.converged
    return dict(seconds=seconds, iterations=res.n_iterations, covariance_seconds=cov_s), solution_of(res.state)


def run_scipy(case, x_scale="direction"):
    import scipy.sparse as sp
    from scipy.optimize import least_squares
    problem, init = case["problem"], case["init"]
    t0 = time.perf_counter()
    pk, stars, fun = make_residual(problem, init)
    R = len(stars)
    rows, cols = [], []
    star_rows = np.arange(2 * R).reshape(R, 2)
    for j in range(3):
        cols.append(3 * stars.frame + j)
        rows.append(star_rows)
    cam_rot_col = {i: pk.off_c + 3 * k for k, i in enumerate(pk.nonref)}
    for i in range(problem.n_cameras):
        sel = np.flatnonzero(stars.cam == i)
        cand = ([cam_rot_col[i] + j for j in range(3)] if i in cam_rot_col else []) + \
               [pk.off_p + 5 * i + j for j in range(5)]
        for c in cand:
            rows.append(star_rows[sel])
            cols.append(np.full(len(sel), c))
    rr = [np.concatenate([r.ravel() for r in rows])]  # each (k, 2) star rows against (k,) columns
    cc = [np.concatenate([np.repeat(c, 2) for c in cols])]
    nxt = 2 * R
    for i in range(problem.n_cameras):  # intrinsics priors
        for j in range(5):
            rr.append(np.array([nxt]))
            cc.append(np.array([pk.off_p + 5 * i + j]))
            nxt += 1
    for i in pk.nonref:  # orientation priors
        for j in range(3):
            for jj in range(3):
                rr.append(np.array([nxt + j]))
                cc.append(np.array([cam_rot_col[i] + jj]))
        nxt += 3
    rr, cc = np.concatenate(rr), np.concatenate(cc)
    sparsity = sp.csr_matrix((np.ones(len(rr)), (rr, cc)), shape=(nxt, pk.M))
    state = {"x": pk.x0(), "stop": False}

    def callback(intermediate_result):
        x = intermediate_result.x
        if np.max(np.abs((x - state["x"]) * pk.scale)) < TOL_RAD:
            raise StopIteration
        state["x"] = x.copy()

    xs = 1.0 / pk.scale if x_scale == "direction" else x_scale
    res = least_squares(fun, pk.x0(), jac_sparsity=sparsity, method="trf", x_scale=xs,
                        ftol=REL_TOL, xtol=None, gtol=None, tr_options=dict(atol=1e-12, btol=1e-12),
                        callback=callback)
    seconds = time.perf_counter() - t0
    return dict(seconds=seconds, iterations=int(res.njev), status=int(res.status)), solution_of(pk.state(res.x))


def run_seed(case):
    problem, init = case["problem"], case["init"]
    t0 = time.perf_counter()
    pk, stars, fun = make_residual(problem, init)
    x = pk.x0()
    f = fun(x)
    it = 0
    eps = np.finfo(float).eps ** 0.5
    for it in range(1, 31):
        J = np.empty((len(f), pk.M))
        for m in range(pk.M):  # h_m = (f(x + dx·1_m) − f(x)) / dx
            # √ε·max(1, |x|) for rotations; √ε as an effect on a direction for intrinsics (k2 ≈ 0 would give
            # a step whose effect drowns in round-off, and the iterations stall at ~1e-8 rad)
            dx = eps * max(1.0, abs(x[m])) if m < pk.off_p else eps / pk.scale[m]
            xp = x.copy()
            xp[m] += dx
            J[:, m] = (fun(xp) - f) / dx
        H = J.T @ J
        g = J.T @ f
        del J
        step = -np.linalg.solve(H, g)
        x = x + step
        f = fun(x)
        if np.max(np.abs(step * pk.scale)) < TOL_RAD:
            break
    seconds = time.perf_counter() - t0
    return dict(seconds=seconds, iterations=it), solution_of(pk.state(x))


def run_end_to_end(session_dir: Path, robust: bool):
    from factorgraph_cal.estimation import batched as bt
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.io.session import read_session
    t0 = time.perf_counter()
    s = read_session(session_dir)
    opts = cal.Options(robust=robust, image_motion=robust)
    c = cal.calibrate(s, opts)
    seconds = time.perf_counter() - t0
    st = bt.State(np.array([R for _, R, _ in c.frames]), np.array([r.R_vf_cam for r in c.cameras]),
                  np.array([r.intrinsics for r in c.cameras]), None)
    return dict(seconds=seconds, iterations=c.iterations), solution_of(st)


def run_fit_family(case, family: bool, fast: bool):
    """estimator.fit (least squares, no image motion) with or without the relative-rotation family."""
    import gtsam

    from factorgraph_cal.estimation import families as fm
    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.estimation.estimator import fit
    from factorgraph_cal.geometry import rotations as ro
    problem, init = case["problem"], case["init"]
    fams = ()
    if family:
        Q = ro.matrix_from_ypr_deg([3.0, -1.5, 0.7])
        R, frames = init["R_enu_vf"], problem.frame_numbers
        inc = {(int(frames[n]), int(frames[n + 1])): (R[n] @ Q).T @ (R[n + 1] @ Q) for n in range(len(frames) - 1)}
        fams = (fm.RelativeRotationFamily(inc, 2 * ARCSEC_RAD, prior_sigma_rad=np.radians(5)),)
    values = gtsam.Values()
    for n in range(problem.n_frames):
        values.insert(gr.A(n), gtsam.Rot3(init["R_enu_vf"][n]))
    for i in range(problem.n_cameras):
        if i != problem.reference:
            values.insert(gr.C(i), gtsam.Rot3(init["R_vf_cam"][i]))
        values.insert(gr.K(i), np.array(init["p"][i]))
    t0 = time.perf_counter()
    f = fit(problem, gr.GraphOptions(True, None, None), robust=False, families=fams, init_values=values, fast=fast)
    seconds = time.perf_counter() - t0
    sol = dict(R_enu_vf=np.array([f.values.atRot3(gr.A(n)).matrix() for n in range(problem.n_frames)]),
               R_vf_cam=np.array([np.eye(3) if i == problem.reference else f.values.atRot3(gr.C(i)).matrix()
                                  for i in range(problem.n_cameras)]),
               p=np.array([f.values.atVector(gr.K(i)) for i in range(problem.n_cameras)]))
    return dict(seconds=seconds, iterations=f.iterations), sol


def worker(method: str, case_file: Path, session_dir: Path, sol_file: Path):
    if method in IMU_METHODS:
        row, sol = run_calibrate_imu(session_dir, method == "ours_calibrate_imu")
    elif method in FAMILY_METHODS:
        with open(case_file, "rb") as fh:
            case = pickle.load(fh)
        row, sol = run_fit_family(case, method != "ours_fit", method != "ours_fit_family_reference")
    elif method in ("ours_end_to_end", "ours_end_to_end_robust"):
        row, sol = run_end_to_end(session_dir, method == "ours_end_to_end_robust")
    else:
        with open(case_file, "rb") as fh:
            case = pickle.load(fh)
        row, sol = {"ours_solve": run_ours_solve, "scipy_trf_sparse": run_scipy, "seed_dense_gn": run_seed}[method](case)
    np.savez(sol_file, **sol)
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("ROW " + json.dumps(row), flush=True)


# ============================================================================ the parent


def max_difference_arcsec(a: dict, b: dict, scale_p: np.ndarray) -> float:
    """Largest difference of two solutions as an angle on a direction (″): frame and camera rotations,
    intrinsics through their effect at the sensor corner (graph.key_scale_rad)."""
    from factorgraph_cal.geometry import rotations as ro
    d = 0.0
    for key in ("R_enu_vf", "R_vf_cam"):
        for Ra, Rb in zip(a[key], b[key]):
            d = max(d, ro.angle_rad(Ra.T @ Rb))
    d = max(d, float(np.max(np.abs((a["p"] - b["p"]) * scale_p))))
    return d / ARCSEC_RAD


def run_method(method, case_file, session_dir, sol_file, env):
    cmd = [sys.executable, __file__, "--worker", method, "--case", str(case_file), "--session", str(session_dir),
           "--solution", str(sol_file)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    for line in out.stdout.splitlines():
        if line.startswith("ROW "):
            return json.loads(line[4:])
    raise RuntimeError(f"{method} failed:\n{out.stdout}\n{out.stderr}")


def fit_exponent(n_obs, seconds) -> float:
    return float(np.polyfit(np.log(n_obs), np.log(seconds), 1)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,600,5000,20000")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/fgcal-bench"))
    ap.add_argument("--mag-limit", type=float, default=6.6)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--long-run-s", type=float, default=240.0,
                    help="a run expected to take longer (extrapolated from the smaller sizes) is repeated once "
                         "only; one expected to exceed 4× this is skipped and its estimate printed")
    ap.add_argument("--imu", action="store_true", help="the IMU case (paper-imu) instead of the sizes")
    ap.add_argument("--imu-scales", default="1,4", help="with --imu: the positions' durations × these")
    ap.add_argument("--worker")
    ap.add_argument("--case", type=Path)
    ap.add_argument("--session", type=Path)
    ap.add_argument("--solution", type=Path)
    a = ap.parse_args(argv)
    if a.worker:
        worker(a.worker, a.case, a.session, a.solution)
        return 0
    from factorgraph_cal.estimation import graph as gr
    sizes = [int(s) for s in a.sizes.split(",")]
    methods = a.methods.split(",")
    a.workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if a.imu:
        return imu_main(a, env)
    total_mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    rows, seed_fit = [], []
    for N in sizes:
        session_dir = simulate_session(N, a.workdir / f"session-{N}", a.mag_limit)
        case_file = a.workdir / f"case-{N}.pkl"
        case = build_case(session_dir, case_file)
        problem = case["problem"]
        scale_p = np.array([gr.key_scale_rad(problem, gr.K(i), 5) for i in range(problem.n_cameras)])
        n_obs, M = case["n_obs"], 3 * problem.n_frames + 3 * (problem.n_cameras - 1) + 5 * problem.n_cameras
        print(f"N = {N}: {n_obs} observations, {M} parameters", flush=True)
        sols = {}
        for method in methods:
            seed_est = None
            if method == "seed_dense_gn" and len(seed_fit) >= 1:
                est_s, mem = estimate_seed(seed_fit, n_obs, M)
                seed_est = est_s
                if est_s > SEED_LIMIT_S or mem > 0.8 * total_mem:
                    print(f"  {method}: skipped, estimated {est_s:.0f} s and a {mem / 1e9:.1f} GB Jacobian", flush=True)
                    rows.append(dict(method=method, n_frames=N, n_obs=n_obs, seconds=None, iterations=None,
                                     peak_rss_mb=None, skipped=True, estimated_seconds=est_s,
                                     jacobian_gb=mem / 1e9))
                    continue
            repeats = a.repeats
            expect = extrapolate(rows, method, n_obs)
            if method != "seed_dense_gn" and expect is not None:
                if expect > 4 * a.long_run_s:
                    print(f"  {method}: skipped, estimated {expect:.0f} s (extrapolated in n_obs from the smaller "
                          f"sizes)", flush=True)
                    rows.append(dict(method=method, n_frames=N, n_obs=n_obs, seconds=None, iterations=None,
                                     peak_rss_mb=None, skipped=True, estimated_seconds=expect))
                    continue
                if expect > a.long_run_s:
                    repeats = 1
            if seed_est is not None and seed_est > a.long_run_s:
                repeats = 1
            reps = []
            for r in range(repeats):
                sol_file = a.workdir / f"sol-{method}-{N}.npz"
                reps.append(run_method(method, case_file, session_dir, sol_file, env))
                print(f"  {method} repeat {r + 1}: {reps[-1]['seconds']:.3f} s, {reps[-1]['iterations']} iterations, "
                      f"{reps[-1]['peak_rss_mb']:.0f} MB", flush=True)
            with np.load(sol_file) as z:
                sols[method] = {k: z[k] for k in z.files}
            row = dict(method=method, n_frames=N, n_obs=n_obs,
                       seconds=statistics.median(x["seconds"] for x in reps),
                       iterations=reps[0]["iterations"],
                       peak_rss_mb=max(x["peak_rss_mb"] for x in reps),
                       seconds_all=[x["seconds"] for x in reps])
            if "covariance_seconds" in reps[0]:
                row["covariance_seconds"] = statistics.median(x["covariance_seconds"] for x in reps)
            if method == "seed_dense_gn":
                seed_fit.append((n_obs, M, row["seconds"] / max(row["iterations"], 1), row["iterations"]))
            rows.append(row)
        if "ours_fit_family" in sols and "ours_fit_family_reference" in sols:
            d = max_difference_arcsec(sols["ours_fit_family"], sols["ours_fit_family_reference"], scale_p)
            for row in rows:
                if row["method"] == "ours_fit_family_reference" and row["n_frames"] == N:
                    row["max_diff_vs_fast_arcsec"] = d
            print(f"  ours_fit_family_reference vs ours_fit_family: max difference {d:.2e}″", flush=True)
        if "ours_solve" in sols:
            for method, sol in sols.items():
                if method not in ("ours_solve", *FAMILY_METHODS):
                    d = max_difference_arcsec(sols["ours_solve"], sol, scale_p)
                    for row in rows:
                        if row["method"] == method and row["n_frames"] == N:
                            row["max_diff_vs_ours_arcsec"] = d
                    print(f"  {method} vs ours_solve: max difference {d:.2e}″", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    print()
    print(markdown(rows, sizes))
    return 0


def extrapolate(rows, method, n_obs):
    """Expected seconds of ``method`` at ``n_obs``: a power law through its measured sizes (exponent
    ≥ 1, from the last two sizes), None before two sizes (or one: linear)."""
    pts = [(r["n_obs"], r["seconds"]) for r in rows if r["method"] == method and r.get("seconds")]
    if not pts:
        return None
    if len(pts) == 1:
        return pts[0][1] * n_obs / pts[0][0]
    (n1, t1), (n2, t2) = pts[-2], pts[-1]
    k = max(1.0, np.log(t2 / t1) / np.log(n2 / n1))
    return t2 * (n_obs / n2) ** k


def estimate_seed(seed_fit, n_obs, M):
    """Seed time per iteration ∝ M × (residual evaluation ∝ n_obs) + the normal equations ∝ n_obs M²,
    from the measured sizes (least squares on both terms), times the iterations of the largest one."""
    A = np.array([[m * n, n * m * m] for n, m, _, _ in seed_fit], dtype=float)
    y = np.array([t for _, _, t, _ in seed_fit])
    if len(seed_fit) >= 2:
        c = np.linalg.lstsq(A, y, rcond=None)[0]
        c = np.maximum(c, 0)
    else:
        c = np.array([y[0] / A[0, 0], 0.0])
    per_it = c[0] * M * n_obs + c[1] * n_obs * M * M
    iters = seed_fit[-1][3]
    return float(per_it * iters), 8.0 * (2 * n_obs) * M


def markdown(rows, sizes) -> str:
    by = {(r["method"], r["n_frames"]): r for r in rows}

    def cell(m, N):
        r = by.get((m, N))
        if r is None:
            return "—"
        if r.get("skipped"):
            gb = f", {r['jacobian_gb']:.0f} GB Jacobian" if "jacobian_gb" in r else ""
            return f"not run (est. ≈ {r['estimated_seconds']:.0f} s{gb})"
        reps = len(r.get("seconds_all", [])) or 1
        return (f"{r['seconds']:.3f} s / {r['iterations']} it / {r['peak_rss_mb']:.0f} MB"
                + (" (1 run)" if reps == 1 else ""))
    methods = [m for m in METHODS + FAMILY_METHODS if any(k[0] == m for k in by)]
    out = ["| N frames | observations | " + " | ".join(f"`{m}`" for m in methods)
           + " | ours covariance | speed-up vs seed (e2e) | vs scipy (solve) | max diff (″) seed, scipy |",
           "|---" * (len(methods) + 6) + "|"]
    for N in sizes:
        ours = by.get(("ours_solve", N))
        n_obs = next(r["n_obs"] for r in rows if r["n_frames"] == N)
        seed, sci, e2e = by.get(("seed_dense_gn", N)), by.get(("scipy_trf_sparse", N)), by.get(("ours_end_to_end", N))
        sp_seed = (f"{seed['seconds'] / e2e['seconds']:.0f}×" if seed and not seed.get("skipped") and e2e else
                   (f"≈ {seed['estimated_seconds'] / e2e['seconds']:.0f}× (est.)" if seed and e2e else "—"))
        sp_sci = (f"{sci['seconds'] / ours['seconds']:.2f}×" if sci and ours and sci.get("seconds") else
                  (f"≈ {sci['estimated_seconds'] / ours['seconds']:.0f}× (est.)" if sci and ours else "—"))
        cov = (f"{ours['covariance_seconds']:.3f} s ({100 * ours['covariance_seconds'] / ours['seconds']:.0f} %)"
               if ours else "—")
        diffs = ", ".join(f"{by[(m, N)]['max_diff_vs_ours_arcsec']:.1e}" if (m, N) in by and
                          "max_diff_vs_ours_arcsec" in by[(m, N)] else "—" for m in ("seed_dense_gn", "scipy_trf_sparse"))
        out.append(f"| {N} | {n_obs} | " + " | ".join(cell(m, N) for m in methods)
                   + f" | {cov} | {sp_seed} | {sp_sci} | {diffs} |")
    for m in ("ours_solve", "ours_end_to_end", "ours_end_to_end_robust"):
        pts = [(r["n_obs"], r["seconds"]) for r in rows if r["method"] == m and r.get("seconds")]
        if len(pts) >= 2:
            out.append(f"\nGrowth exponent of `{m}` time in the number of observations (least-squares fit of "
                       f"log t on log n over {len(pts)} sizes): {fit_exponent(*zip(*pts)):.3f}")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
