"""The ``fgcal`` command (also ``python -m factorgraph_cal``).

Exit status: 0 success, 2 invalid input (one line on stderr, no traceback),
1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import sys
import unicodedata
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from factorgraph_cal import __version__
from factorgraph_cal.atomic import (
    OutputDir,
    OutputPathError,
    check_single_file_target,
    refuse_input_overlap,
    refuse_interrupted,
    staged_file,
)

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def printable(text: str) -> str:
    """``text`` with terminal control characters (ESC, BEL, CR, …; text from input can carry them) shown
    as escapes instead of acting on the terminal; newlines and tabs kept."""
    return "".join(c if c in "\n\t" or (unicodedata.category(c) not in ("Cc", "Cf") or c == "\u200d")
                   else f"\\x{ord(c):02x}" if ord(c) < 256 else f"\\u{ord(c):04x}" for c in str(text))


def _print_warning(message, category, filename, lineno, file=None, line=None):
    print(printable(f"fgcal: warning: {' '.join(str(message).split())}"), file=sys.stderr)


def _utc_seconds(canonical: str) -> float:
    from factorgraph_cal.tables import parse_utc

    _, (days, ns) = parse_utc(canonical)
    return days * 86400.0 + ns * 1e-9


def cmd_info(args) -> int:
    """Validate a session and summarize it."""
    from factorgraph_cal import rotations
    from factorgraph_cal.session import read_session

    s = read_session(args.session)
    out = []
    p = out.append
    p(f"session     {s.name}  ({s.path})")
    lat, lon = s.site.latitude_deg, s.site.longitude_deg
    p(f"site        {abs(lat):.5f}° {'N' if lat >= 0 else 'S'}, {abs(lon):.5f}° {'E' if lon >= 0 else 'W'}, "
      f"{s.site.height_m:.1f} m above WGS84")
    w = s.weather
    parts = []
    for value, fmt in ((w.pressure_hpa, "{:.1f} hPa"), (w.temperature_c, "{:.1f} °C"),
                       (w.relative_humidity, "RH {:.2f}"), (w.wavelength_um, "λ {:.3f} µm")):
        if value is not None:
            parts.append(fmt.format(value))
    p(f"weather     {', '.join(parts) if parts else 'not given'}"
      f"{'' if all(v is not None for v in vars(w).values()) else '  (missing values: standard atmosphere)'}")
    if s.earth_orientation is not None:
        e = s.earth_orientation
        p(f"EOP         given in session.toml: UT1−UTC {e.dut1_s:+.4f} s, xp {e.xp_arcsec:.4f}″, yp {e.yp_arcsec:.4f}″")
    else:
        from factorgraph_cal.astrometry import AstrometryError, as_utc_time, earth_orientation

        try:
            eop = earth_orientation(as_utc_time(list(s.frames.time_utc))).summary()
            p(f"EOP         {eop['source']}: UT1−UTC {eop['dut1_s'][0]:+.4f} … {eop['dut1_s'][1]:+.4f} s, "
              f"xp {eop['xp_arcsec'][0]:.4f}″, yp {eop['yp_arcsec'][0]:.4f}″")
        except AstrometryError as exc:
            p(f"EOP         NOT AVAILABLE: {exc}")

    p(f"cameras     {len(s.cameras)} (reference: {s.reference_camera.id})")
    p(f"  {'id':<10} {'sensor px':>11} {'pixel µm':>8} {'F mm':>9} {'FOV deg':>13} {'nominal ψ, ϑ, γ deg':>26}")
    for c in s.cameras:
        f_px = c.focal_length_mm / (c.pixel_size_um * 1e-3)
        fov = [np.degrees(2 * np.arctan(n / 2 / f_px)) for n in (c.width_px, c.height_px)]
        ypr = rotations.ypr_deg_from_matrix(c.R_vf_cam_nominal) + 0.0  # no "-0.00"
        p(f"  {c.id:<10} {f'{c.width_px}×{c.height_px}':>11} {c.pixel_size_um:>8.2f} {c.focal_length_mm:>9.3f} "
          f"{f'{fov[0]:.2f}×{fov[1]:.2f}':>13} {f'{ypr[0]:.2f}, {ypr[1]:.2f}, {ypr[2]:.2f}':>26}")

    fr = s.frames
    secs = np.array([_utc_seconds(t) for t in fr.time_utc])
    order = np.argsort(secs)
    span = secs[order[-1]] - secs[order[0]]
    p(f"frames      {len(fr)}, {fr.time_utc[order[0]]} … {fr.time_utc[order[-1]]} ({span / 60:.1f} min)"
      + (f", {len(set(fr.position.tolist()))} positions" if fr.position is not None else ""))

    d = s.detections
    if d is not None and len(d):
        ident = d.identified
        p(f"detections  {len(d)}, identified {ident.sum()} ({100 * ident.mean():.1f} %)")
        cat = s.catalog() if ident.any() else None
        p(f"  {'camera':<10} {'detections':>10} {'identified':>11} {'per frame':>9} {'frames':>7} {'mag range':>14}")
        for c in s.cameras:
            m = d.camera == c.id
            n_frames = len(np.unique(d.frame[m]))
            mags = ""
            if cat is not None and (m & ident).any():
                mag = cat.mag[cat.index_of(d.star_id[m & ident])]
                mags = f"{mag.min():.2f} … {mag.max():.2f}"
            per_frame = m.sum() / n_frames if n_frames else 0.0
            frac = f"{100 * ident[m].mean():.1f} %" if m.any() else "—"
            p(f"  {c.id:<10} {int(m.sum()):>10} {frac:>11} {per_frame:>9.1f} {n_frames:>7} {mags:>14}")
    else:
        p("detections  none (images only: run fgcal detect)")
    if s.images:
        counts = {c.id: sum(1 for k in s.images if k[0] == c.id) for c in s.cameras}
        p("images      " + ", ".join(f"{k}: {v}" for k, v in counts.items()))
    if s.stars is not None:
        p(f"stars.csv   {len(s.stars)} entries override or extend the bundled catalog")
    if s.imu is not None:
        p(f"imu         {len(s.imu)} samples")
    if s.truth is not None:
        p(f"truth       {len(s.truth.cameras)} cameras, {len(s.truth.frames)} frames (simulated session)")
        if s.truth.frames and s.truth.cameras:
            p("  optical axis zenith angle over the frames (true attitudes):")
            R_enu_vf = np.array([f.R_enu_vf for f in s.truth.frames])
            for tc in s.truth.cameras:
                up = (R_enu_vf @ tc.R_vf_cam)[:, 2, 2]  # ENU up-component of the boresight
                z = np.degrees(np.arccos(np.clip(up, -1, 1)))
                p(f"  {tc.id:<10} {z.min():6.2f}° … {z.max():6.2f}°")
    print(printable("\n".join(out)))
    return EXIT_OK


def cmd_simulate(args) -> int:
    """Simulate a session with known truth and write it."""
    from factorgraph_cal.simulate import load_config, simulate, write_simulation

    say = _say(args)
    cfg = load_config(args.preset, args.config)
    if args.config is not None:
        refuse_input_overlap(args.output, [args.config], "new session")
    with OutputDir(args.output, "session", say=say) as od:  # claimed before the simulation runs
        say(f"simulating preset {args.preset!r}" + (f" with {args.config}" if args.config else "")
            + f", seed {args.seed}")
        sim = simulate(cfg, seed=args.seed, images=args.images, progress=say)
        out = write_simulation(sim, od)
        _kept_note(od, say)
    s = sim.session
    print(f"wrote {out}: {len(s.cameras)} cameras, {len(s.frames)} frames, {len(s.detections)} detections"
          f" ({len(sim.wrong_rows)} wrong identifications)" + (f", {len(sim.image_arrays)} images" if args.images else ""))
    return EXIT_OK


def default_output(session_dir: Path) -> Path:
    p = Path(session_dir).resolve()
    return p.parent / f"{p.name}-calibration"


def calibration_options(args):
    """The calibrate.Options of the shared calibration arguments (calibrate, batch, montecarlo)."""
    from factorgraph_cal.calibrate import Options

    return Options(mode=args.mode, model=args.model, fix_intrinsics=args.fix_intrinsics,
                   robust=not args.no_robust, robust_px=args.robust, image_motion=not args.no_image_motion,
                   zenith_limit_deg=args.zenith_limit, refraction=not args.no_refraction)


OUTPUT_FILES = ("results.json", "summary.txt", "camchain.yaml", "log.txt", "residuals.csv", "report.html")


def _say(args):
    return (lambda m: None) if getattr(args, "quiet", False) else (lambda m: print(f"fgcal: {m}", file=sys.stderr))


def _kept_note(od, say) -> None:
    if od.kept:
        say(f"{od.path}: kept what is not this output's ({', '.join(od.kept[:5])}{' …' if len(od.kept) > 5 else ''})")


def cmd_calibrate(args) -> int:
    """Calibrate a session: orientations of the cameras in VF and their intrinsics."""
    from contextlib import ExitStack

    from factorgraph_cal import inspection  # issue 8: residuals.csv, report.html, the --rrd recording
    from factorgraph_cal.batch import load_for_calibration
    from factorgraph_cal.calibrate import calibrate
    from factorgraph_cal.results import calibration_files

    say = _say(args)
    out = args.output or default_output(args.session)
    refuse_input_overlap(out, [args.session], "output directory")
    names = [n for n in OUTPUT_FILES if not (args.no_report and n == "report.html")]
    rrd_inside = None
    if args.rrd is not None:
        refuse_input_overlap(args.rrd, [args.session], "--rrd recording", replaced_whole=False)
        rrd_inside = inspection.rrd_target(args.rrd, out, OUTPUT_FILES)
    with ExitStack() as stack:  # every output claimed before any work
        od = stack.enter_context(OutputDir(out, "calibration", names=names + [rrd_inside] * bool(rrd_inside),
                                           say=say))
        rrd_file = None
        if args.rrd is not None:
            rrd_file = od.file(rrd_inside) if rrd_inside else stack.enter_context(staged_file(args.rrd))
        session = load_for_calibration(args.session, say=say)
        opts = calibration_options(args)
        say(f"calibrating {session.name!r}: {_count(len(session.cameras), 'camera')}, "
            f"{_count(len(session.frames), 'frame')} ({opts.mode}, {opts.model} model)")
        cal = calibrate(session, opts, say=say)
        files = calibration_files(cal)
        for name, text in files.items():
            od.write(name, text)
        written = list(files) + inspection.write(od, session, cal, files["results.json"], report=not args.no_report,
                                                 rrd_file=rrd_file, say=say)
        od.commit()
        _kept_note(od, say)
    print(printable(files["summary.txt"]), end="")
    print(f"wrote {out}/{', '.join(written + [rrd_inside] * bool(rrd_inside))} (calibration {cal.seconds:.1f} s)")
    if args.rrd is not None and not rrd_inside:
        print(f"wrote {args.rrd}")
    return EXIT_OK


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def cmd_report(args) -> int:
    """report.html of a calibration output directory (results.json, residuals.csv, study figures)."""
    from factorgraph_cal import report

    say = _say(args)
    out = Path(args.output_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such output directory; expected the output of fgcal calibrate")
    res, table = report.load_output(out)  # what is wrong in results.json or residuals.csv, said first
    with OutputDir(out, "calibration", names=[report.REPORT_FILE], say=say) as od:
        od.write(report.REPORT_FILE, report.build_html(res, table, out, say))
        od.commit(keep=True)
    print(f"wrote {out / report.REPORT_FILE}")
    return EXIT_OK


def cmd_view(args) -> int:
    """Open a calibration's rerun recording (native viewer, or served on localhost without a display)."""
    from factorgraph_cal import viz

    return viz.view(args.target, web=args.web, web_port=args.port)


@contextmanager
def _sigterm_interrupts():
    """While inside (all of ``main``), SIGTERM (a job scheduler's or a kill's) ends a run as Ctrl-C does:
    pending jobs are cancelled, staging directories removed, the lock released (finished outputs stay and
    --skip-done resumes). The previous handler is restored on leaving."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def cmd_batch(args) -> int:
    """Calibrate many sessions, one job each, locally or on a Dask cluster."""
    from factorgraph_cal import batch

    say = (lambda m: None) if args.quiet else (lambda m: print(f"fgcal: {m}", file=sys.stderr))
    for sess in args.sessions:  # DIR/<session name>, replaced whole, against every session
        refuse_input_overlap(Path(args.output) / Path(sess).resolve().name, args.sessions, "batch output directory")
    # DIR itself is never replaced (only its DIR/<name>, batch.csv and the lock are written): it may hold
    # the sessions, but not be or lie inside one
    refuse_input_overlap(args.output, args.sessions, "batch output directory", replaced_whole=False)
    rows = batch.run_batch(args.sessions, args.output, calibration_options(args), engine=args.engine,
                           jobs=args.jobs, scheduler=args.scheduler, skip_done=args.skip_done, say=say)
    print(batch.table_text(rows), end="")
    print(f"wrote {args.output}/<session>/ and {args.output}/{batch.SUMMARY}")
    return EXIT_FAILURE if any(r.get("status") == "failed" for r in rows) else EXIT_OK


def cmd_montecarlo(args) -> int:
    """Simulate and calibrate many seeds: actual errors against predicted sigmas, NEES."""
    from factorgraph_cal import montecarlo as mc
    from factorgraph_cal.simulate import load_config

    say = (lambda m: None) if args.quiet else (lambda m: print(f"fgcal: {m}", file=sys.stderr))
    cfg = load_config(args.preset, args.config)
    for a in args.set:
        mc.set_key(cfg, a)
    out = args.output or Path(f"montecarlo-{args.preset}")
    seeds = list(range(args.first_seed, args.first_seed + args.runs))
    label = (f"of preset {args.preset!r}" + (f" with {args.config}" if args.config else "")
             + (f" {' '.join(args.set)}" if args.set else "") + f", seeds {seeds[0]}–{seeds[-1]}")
    stats = mc.study(cfg, calibration_options(args), seeds, out, engine=args.engine, jobs=args.jobs,
                     scheduler=args.scheduler, skip_done=args.skip_done, say=say, label=label)
    print(f"montecarlo {label}")
    print(mc.table_text(stats), end="")
    for f in stats["failed"]:
        print(f"seed {f['seed']}: FAILED: {f['error']}")
    print(f"wrote {out}/montecarlo.csv, nees.csv, runs.csv, study.json, normalized_errors.png, nees.png, mapping.png")
    return EXIT_FAILURE if stats["failed"] else EXIT_OK


def cmd_detect(args) -> int:
    """Detect and identify the stars of a session's images; write a new session with detections.csv."""
    from dataclasses import replace

    from factorgraph_cal.identify import detect_session
    from factorgraph_cal.session import read_session, write_session_files

    say = _say(args)
    session = read_session(args.session)
    if not session.images:
        from factorgraph_cal.tables import SessionError

        raise SessionError(args.session, "", "the session has no images/<camera>/<frame> files to detect stars in")
    src = Path(args.session).resolve()
    out = args.output or src.parent / f"{src.name}-detected"
    refuse_input_overlap(out, [src], "new session")
    with OutputDir(out, "session", say=say) as od:  # claimed before the detection runs
        say(f"detecting stars in {_count(len(session.images), 'image')} of {_count(len(session.cameras), 'camera')}")
        dets, report = detect_session(session, say=say, k_sigma=args.k_sigma,
                                      matched_filter_sigma_px=args.matched_filter_sigma_px,
                                      median_background=args.median_background, keep_saturated=args.keep_saturated,
                                      max_centroids=args.max_centroids, deblend=not args.no_deblend)
        write_session_files(replace(session, detections=dets), od)
        od.commit()
        _kept_note(od, say)
    for line in report.lines():
        print(line)
    if report.n_identified == 0:
        print(f"fgcal: warning: no star was identified in any image ({report.n_detections} detections); "
              "check --k-sigma, --max-centroids and the cameras' focal lengths in session.toml", file=sys.stderr)
    print(f"wrote {out} (images copied, detections.csv with star_id)")
    return EXIT_OK


def _virtual_camera(args):
    from factorgraph_cal.session import read_session
    from factorgraph_cal.virtual_camera import VirtualCamera

    from factorgraph_cal.results import ResultsError

    refuse_interrupted(Path(args.calibration).parent, "calibration output")
    session = read_session(args.session)
    try:
        vc = VirtualCamera.from_results(args.calibration, session)
    except (ResultsError, FileNotFoundError):
        raise
    except (OSError, ValueError, KeyError) as exc:
        from factorgraph_cal.tables import SessionError

        raise SessionError(args.calibration, "", f"expected the results.json of a calibration of this session: "
                                                 f"{exc}") from None
    return session, vc


ATTITUDE_HEADER = ("frame,time_utc,psi_deg,theta_deg,gamma_deg,psi_sigma_arcsec,theta_sigma_arcsec,"
                   "gamma_sigma_arcsec,sigma_arcsec,n_stars")


def cmd_attitude(args) -> int:
    """Per-frame attitude of the virtual camera, with its 1σ from P_θ, to CSV."""
    import csv
    import io

    from factorgraph_cal import rotations
    from factorgraph_cal.calibrate import ypr_sigma_arcsec
    from factorgraph_cal.virtual_camera import attitude_of, frame_stars, sigma_arcsec

    out = args.output or Path(args.calibration).parent / "attitude.csv"
    refuse_input_overlap(out, [args.session, args.calibration], "attitude CSV", replaced_whole=False)
    check_single_file_target(out, lambda head: head.startswith(ATTITUDE_HEADER.encode()), "attitude CSV")
    session, vc = _virtual_camera(args)
    if args.cameras is not None and not all(c.strip() for c in args.cameras.split(",")):
        raise OutputPathError(f"--cameras {args.cameras!r}: expected camera ids separated by commas, e.g. cam1,cam3")
    cams = args.cameras.split(",") if args.cameras else list(vc.cameras)
    unknown = [c for c in cams if c not in vc.cameras]
    if unknown:
        raise FileNotFoundError(f"--cameras: {', '.join(unknown)} not in the calibration "
                                f"(cameras: {', '.join(vc.cameras)})")
    if args.selection != "brightest" and not args.brightest:
        print(f"fgcal: warning: --selection {args.selection} has no effect without --brightest R "
              "(all stars are used)", file=sys.stderr)
    stars = frame_stars(session, vc)
    times = dict(zip(session.frames.frame.tolist(), session.frames.time_utc))
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(ATTITUDE_HEADER.split(","))
    n_ok = 0
    for f in sorted(stars):
        a = attitude_of(vc, stars[f], cams, args.brightest, args.selection)
        if a is None:
            continue
        R, parts, n = a
        ypr = rotations.ypr_deg_from_matrix(R)
        sig = ypr_sigma_arcsec(R, parts["total"])
        w.writerow([f, times[f], *(f"{v:.8f}" for v in ypr), *(f"{v:.3f}" for v in sig),
                    f"{sigma_arcsec(parts['total']):.3f}", n])
        n_ok += 1
    if n_ok == 0:
        from factorgraph_cal.tables import SessionError

        need = f"{args.brightest} " if args.brightest else "2 "
        raise SessionError(args.session, "", f"no frame has {need}usable identified stars of {'+'.join(cams)} "
                                             "(nothing written)")
    with staged_file(out) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
    print(f"wrote {out}: {n_ok} of {len(session.frames)} frames with an attitude from {'+'.join(cams)}"
          + (f", {args.brightest} stars ({args.selection})" if args.brightest else ""))
    return EXIT_OK


STUDY_FILES = ("study.csv", "figure2.png", "figure3.png")


def cmd_study(args) -> int:
    """The published configuration study: σ_X(R) per camera subset, study.csv and figures."""
    from factorgraph_cal import study
    from factorgraph_cal.virtual_camera import frame_stars

    say = _say(args)
    out = args.output or Path(args.calibration).parent / "study"
    refuse_input_overlap(out, [args.session, args.calibration], "study directory")
    with OutputDir(out, "study", names=STUDY_FILES, say=say) as od:
        session, vc = _virtual_camera(args)
        truth = None
        if args.reference == "truth":
            truth, d_arcsec = study.truth_reference(session, vc)
            say(f"against the true attitudes; the estimated VF is {d_arcsec:.1f}″ from the true VF (removed)")
        say(f"study: {len(study.configurations(vc.cameras))} configurations × R = 4 … 17 over "
            f"{_count(len(session.frames), 'frame')}, selection {args.selection}, reference {args.reference}")
        stars = frame_stars(session, vc)
        rows, theta = study.run_study(vc, stars, selection=args.selection, truth=truth)
        residuals = study.star_residuals_arcsec(vc, stars)
        od.write("study.csv", study.study_csv(rows))
        study.figures(rows, theta, residuals, od.stage, selection=args.selection, reference=args.reference)
        od.commit()
        _kept_note(od, say)
    table = {(r["configuration"], r["R"]): r for r in rows}
    confs = list(dict.fromkeys(r["configuration"] for r in rows))
    print(f"{'configuration':<18}" + "".join(f"{'R=' + str(R):>12}" for R in (5, 10, 17)) + "   (σ_X ″ / predicted)")
    for c in confs:
        cells = []
        for R in (5, 10, 17):
            r = table.get((c, R))
            cells.append(f"{r['sigma_arcsec']:.2f}/{r['predicted_sigma_arcsec']:.1f}" if r else "—")
        print(f"{c:<18}" + "".join(f"{x:>12}" for x in cells))
    summary = study.configuration_summary({k: r["sigma_arcsec"] for k, r in table.items()}, vc.cameras)
    lo, hi = study.SUMMARY_R[0], study.SUMMARY_R[-1]
    if summary["gain"]:
        g = summary["gain"]
        print(f"R = {lo} … {hi}: every multi-camera configuration at least {g['value']:.1f}× more accurate than every "
              f"single camera (smallest at R = {g['R']}: {g['single']} against {g['multi']})")
    if summary["excess"]:
        e = summary["excess"]
        print(f"R = {lo} … {hi}: the worst configuration short of all cameras is {100 * e['value']:.0f} % above "
              f"{'+'.join(vc.cameras)} ({e['configuration']} at R = {e['R']})")
    print(f"wrote {out}/study.csv, figure2.png, figure3.png")
    return EXIT_OK


def _number_in(lo: float, hi: float, *, lo_open=True, what="a number"):
    """argparse type: a finite float in (lo, hi] (or [lo, hi] with lo_open=False)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        ok = np.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {what} in {'(' if lo_open else '['}{lo:g}, {hi:g}], "
                                             f"got {text!r}")
        return v
    return parse


def _int_at_least(lo: int, hi: int | None = None):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = lo - 1
        if n < lo or (hi is not None and n > hi):
            raise argparse.ArgumentTypeError(f"expected a whole number ≥ {lo}" + (f" and ≤ {hi}" if hi else "")
                                             + f", got {text!r}")
        return n
    return parse


def add_selection_argument(c) -> None:
    from factorgraph_cal.virtual_camera import SELECTIONS

    c.add_argument("--selection", choices=SELECTIONS, default="brightest",
                   help="which R stars: 'brightest' — the R brightest of the cameras together (the published rule; "
                        "default); 'balanced' — the cameras take turns, each one's brightest first, so that the R "
                        "stars span every camera that sees stars")


def add_calibration_arguments(c) -> None:
    """The calibration options, shared by calibrate, batch and montecarlo."""
    c.add_argument("--mode", choices=("joint", "sequential"), default="joint",
                   help="joint: one graph (default); sequential: intrinsics per camera first, then orientations")
    c.add_argument("--model", choices=("full", "paper"), default="full", help="astrometry model (default full)")
    rob = c.add_mutually_exclusive_group()
    rob.add_argument("--robust", type=_number_in(0, 1e6, what="a threshold in px"), metavar="THRESH_PX",
                     help="Huber threshold on a star's 2-D residual in px (default: 4 × the robust residual sigma)")
    rob.add_argument("--no-robust", action="store_true", help="plain least squares")
    c.add_argument("--fix-intrinsics", action="store_true", help="hold the factory intrinsics of session.toml")
    c.add_argument("--no-image-motion", action="store_true",
                   help="treat every star as independent (no per-(frame, camera) image-motion variable)")
    c.add_argument("--zenith-limit", type=_number_in(0, 90, what="a zenith angle in degrees"), metavar="DEG",
                   help="exclude stars farther from the zenith (default 70° full, 50° paper)")
    c.add_argument("--no-refraction", action="store_true",
                   help="the site is not known precisely (e.g. an archive): skip refraction, with a warning")


def add_engine_arguments(p) -> None:
    """Where the jobs run (batch, montecarlo)."""
    p.add_argument("--jobs", type=int, metavar="N",
                   help="worker processes of the local pool or of the Dask LocalCluster (default: the CPUs "
                        "this process may use); with --scheduler the cluster's workers decide")
    p.add_argument("--engine", choices=("local", "dask"), default="local",
                   help="local: a process pool (default); dask: dask.distributed (pip install "
                        "'factorgraph_cal[dask]'), a LocalCluster unless --scheduler is given")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="address of a running Dask scheduler (with --engine dask); paths must be the same on "
                        "every worker")
    p.add_argument("--skip-done", action="store_true",
                   help="keep the outputs that are complete and verified from an earlier run; do the rest")
    p.add_argument("--quiet", action="store_true", help="no progress messages")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fgcal",
        description="Calibrate a multi-camera star sensor from a recorded night session.",
    )
    parser.add_argument("--version", action="version", version=f"fgcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    info = sub.add_parser("info", help="validate a session and summarize it",
                          description="Validate a session directory (docs/session-format.md) and summarize it: "
                                      "cameras, frames, time span, detections and identified fraction per camera.")
    info.add_argument("session", type=Path, help="the session directory")
    info.set_defaults(func=cmd_info)

    from factorgraph_cal.simulate import preset_names

    sim = sub.add_parser("simulate", help="simulate a session with known truth",
                         description="Simulate a calibration session of the real sky (Hipparcos, full astrometry) "
                                     "with known truth (truth.toml), and write it in the session format.")
    sim.add_argument("output", type=Path, help="the new session directory (new, empty, or an earlier fgcal session output, whose files are replaced)")
    sim.add_argument("--preset", default="paper", choices=preset_names(),
                     help="named configuration (default: paper, the published experiment)")
    sim.add_argument("--config", type=Path, help="TOML file whose tables override the preset's")
    sim.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (default 0); same seed, same bytes")
    sim.add_argument("--images", action="store_true", help="also render 16-bit FITS frames")
    sim.add_argument("--quiet", action="store_true", help="no progress messages")
    sim.set_defaults(func=cmd_simulate)

    c = sub.add_parser("calibrate", help="calibrate the cameras' orientations and intrinsics",
                       description="Estimate every camera's orientation relative to the reference camera (VF) and "
                                   "its intrinsics from the identified stars of a session, with a GTSAM factor graph "
                                   "solved by Levenberg–Marquardt, and their joint covariance.")
    c.add_argument("session", type=Path, help="the session directory")
    c.add_argument("-o", "--output", type=Path, help="output directory (default: SESSION-calibration/ beside it)")
    add_calibration_arguments(c)
    c.add_argument("--no-report", action="store_true", help="do not write OUT/report.html (fgcal report OUT later)")
    c.add_argument("--rrd", type=Path, metavar="FILE",
                   help="also save a rerun recording of the residuals (e.g. OUT/session.rrd; fgcal view OUT)")
    c.add_argument("--quiet", action="store_true", help="no progress messages")
    c.set_defaults(func=cmd_calibrate)

    rp = sub.add_parser("report", help="write report.html of a calibration output directory",
                        description="Plots and tables of a calibration (results.json and residuals.csv of fgcal "
                                    "calibrate; figures 2 and 3 of fgcal study when OUT/study/ holds them) into "
                                    "OUT/report.html, self-contained.")
    rp.add_argument("output_dir", type=Path, metavar="OUT", help="output directory of fgcal calibrate")
    rp.add_argument("--quiet", action="store_true", help="no progress messages")
    rp.set_defaults(func=cmd_report)

    v = sub.add_parser("view", help="open the rerun recording of a calibration",
                       description="Open OUT/session.rrd (or an .rrd file) in the rerun viewer where a display "
                                   "exists; otherwise serve it on localhost and print the address to open.")
    v.add_argument("target", type=Path, metavar="OUT|FILE.rrd")
    v.add_argument("--web", action="store_true", help="serve to a web browser even where a display exists")
    v.add_argument("--port", type=_int_at_least(1, 65535), help="web viewer port (default: a free one)")
    v.set_defaults(func=cmd_view)

    d = sub.add_parser("detect", help="detect and identify the stars of a session's images",
                       description="Detect stars in images/<camera>/<frame>.*, identify them (tetra3rs lost in "
                                   "space, then tracking frame to frame with the Earth's rotation), and write a new "
                                   "session whose detections.csv has star_id. The input is never modified.")
    d.add_argument("session", type=Path, help="the session directory with images/<camera>/<frame> files")
    d.add_argument("-o", "--output", type=Path, help="the new session (default: SESSION-detected beside it)")
    d.add_argument("--k-sigma", type=_number_in(0, 1e3, what="a threshold in σ"), default=5.0, help="detection threshold in σ of the noise (default 5)")
    d.add_argument("--matched-filter-sigma-px", type=_number_in(0, 20, what="a PSF σ in px"), default=None,
                   metavar="SIGMA_PX",
                   help="faint frames: detect on the frame convolved with a Gaussian of this σ (the PSF's), "
                        "rank candidates by its SNR")
    d.add_argument("--median-background", action="store_true",
                   help="faint frames: subtract from each image the per-pixel median of its camera's images "
                        "(hot pixels, fixed pattern; the mount must move between frames)")
    d.add_argument("--keep-saturated", action="store_true",
                   help="keep saturated stars (short exposures: the few bright stars are often saturated)")
    d.add_argument("--no-deblend", action="store_true",
                   help="do not split blends of close stars by a Gaussian PSF fit (they are then rejected or "
                        "measured as one)")
    d.add_argument("--max-centroids", type=_int_at_least(4), default=30,
                   help="brightest detections given to the lost-in-space solver (default 30; ≥ 4, a pattern)")
    d.add_argument("--quiet", action="store_true", help="no progress messages")
    d.set_defaults(func=cmd_detect)

    a = sub.add_parser("attitude", help="per-frame attitude of the calibrated virtual camera",
                       description="Attitude R_enu_vf of every frame from the pooled stars of the calibrated cameras "
                                   "(Wahba), with its 1σ from the error model P_θ, to CSV.")
    a.add_argument("session", type=Path, help="the session directory that was calibrated")
    a.add_argument("--calibration", type=Path, required=True, help="results.json of fgcal calibrate")
    a.add_argument("--cameras", help="comma-separated camera ids (default: all calibrated cameras)")
    a.add_argument("--brightest", type=_int_at_least(2), metavar="R",
                   help="use R stars, the brightest first (see --selection)")
    add_selection_argument(a)
    a.add_argument("-o", "--output", type=Path, help="CSV file (default: attitude.csv beside results.json)")
    a.set_defaults(func=cmd_attitude)

    st = sub.add_parser("study", help="the published camera-configuration study",
                        description="For every non-empty subset of cameras and R = 4 … 17 brightest stars: the "
                                    "attitude error against the calibrated per-frame attitude, study.csv and the "
                                    "figures 2 and 3 of the source.")
    st.add_argument("session", type=Path, help="the session directory that was calibrated")
    st.add_argument("--calibration", type=Path, required=True, help="results.json of fgcal calibrate")
    st.add_argument("-o", "--output", type=Path, help="output directory (default: study/ beside results.json)")
    add_selection_argument(st)
    from factorgraph_cal.study import REFERENCES

    st.add_argument("--reference", choices=REFERENCES, default="calibrated",
                    help="what θ_X is measured against: 'calibrated' — the calibrated per-frame attitude ψ_n "
                         "(the published study; default); 'truth' — a simulated session's true attitudes, the one "
                         "constant rotation between the true and the estimated VF removed (truth.toml needed)")
    st.add_argument("--quiet", action="store_true", help="no progress messages")
    st.set_defaults(func=cmd_study)

    b = sub.add_parser("batch", help="calibrate many sessions, locally or on a Dask cluster",
                       description="Calibrate every SESSION as fgcal calibrate does, one job each, into "
                                   "DIR/<session directory name>/ (atomically, with the completion marker "
                                   "batch.json); a failing session is reported and the others go on. Closing table "
                                   "on stdout and DIR/batch.csv. Exit 1 if any session failed.")
    b.add_argument("sessions", type=Path, nargs="+", metavar="SESSION", help="session directories")
    b.add_argument("-o", "--output", type=Path, default=Path("batch-calibration"),
                   help="output directory (default: batch-calibration/)")
    add_engine_arguments(b)
    add_calibration_arguments(b)
    b.set_defaults(func=cmd_batch)

    m = sub.add_parser("montecarlo", help="simulate and calibrate many seeds: actual error against predicted",
                       description="Simulate and calibrate RUNS seeds of a preset (each in a temporary directory, "
                                   "removed after); per camera and parameter the actual error against the truth, "
                                   "the predicted sigma, their ratio, and the NEES with its chi-square bounds; "
                                   "montecarlo.csv, nees.csv, runs.csv, study.json and plots in DIR. "
                                   "Exit 1 if any run failed.")
    m.add_argument("--preset", default="paper", choices=preset_names(), help="simulation preset (default: paper)")
    m.add_argument("--config", type=Path, help="TOML file whose tables override the preset's")
    m.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key, e.g. noise.wrong_id_fraction=0.02 (repeatable)")
    m.add_argument("--runs", type=_int_at_least(2), default=200, help="number of seeds (default 200)")
    m.add_argument("--first-seed", type=_int_at_least(0), default=1000, help="seeds are FIRST … FIRST+RUNS−1 (default 1000)")
    m.add_argument("-o", "--output", type=Path, help="output directory (default: montecarlo-PRESET/)")
    add_engine_arguments(m)
    add_calibration_arguments(m)
    m.set_defaults(func=cmd_montecarlo)
    return parser


def main(argv=None) -> int:
    """``fgcal``: SIGTERM is Ctrl-C from the first line on (the imports of GTSAM and astropy take a while)."""
    try:
        with _sigterm_interrupts():
            return _main(argv)
    except KeyboardInterrupt:
        print("fgcal: interrupted", file=sys.stderr)
        return 130
    except ImportError as exc:  # an interrupt during a lazy import surfaces as the module's ImportError
        if isinstance(exc.__context__, KeyboardInterrupt):
            print("fgcal: interrupted", file=sys.stderr)
            return 130
        raise


def _main(argv) -> int:
    from factorgraph_cal.astrometry import AstrometryError
    from factorgraph_cal.calibrate import CalibrationError
    from factorgraph_cal.engines import EngineError
    from factorgraph_cal.simulate import ConfigError
    from factorgraph_cal.residuals import OutputError
    from factorgraph_cal.results import ResultsError
    from factorgraph_cal.tables import SessionError

    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.showwarning = _print_warning
    try:
        return args.func(args)
    except (SessionError, ConfigError, AstrometryError, CalibrationError, EngineError, OutputPathError,
            ResultsError, OutputError) as exc:
        _error(str(exc))
        return EXIT_BAD_INPUT
    except OSError as exc:  # the OS's own (a read-only file system, a full disk, no permission …): path first
        if exc.errno is not None and exc.filename:
            _error(f"{exc.filename}: {(exc.strerror or str(exc)).lower()}")
        else:
            _error(str(exc))
        return EXIT_BAD_INPUT


def _error(message: str) -> None:
    print(printable(f"fgcal: error: {' '.join(message.split())}"), file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
