"""The ``fgcal`` command (also ``python -m factorgraph_cal``): the parser and the error handling.

Exit status: 0 success, 2 invalid input (one line on stderr, no traceback),
1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from factorgraph_cal import __version__
from factorgraph_cal.analysis.study import REFERENCES
from factorgraph_cal.analysis.truth_score import TruthError
from factorgraph_cal.analysis.virtual_camera import SELECTIONS
from factorgraph_cal.cli.calibrate import cmd_calibrate, cmd_report, cmd_view
from factorgraph_cal.cli.compare import add_compare_parser
from factorgraph_cal.cli.evaluate import add_evaluate_parser
from factorgraph_cal.cli.common import EXIT_BAD_INPUT, _print_warning, printable
from factorgraph_cal.cli.info import cmd_info
from factorgraph_cal.cli.init import add_init_parser
from factorgraph_cal.cli.runs import cmd_batch, cmd_montecarlo
from factorgraph_cal.cli.sessions import add_unit_argument, cmd_detect, cmd_simulate
from factorgraph_cal.cli.virtual import cmd_attitude, cmd_study
from factorgraph_cal.errors import CalibrationError
from factorgraph_cal.estimation.detections import OutputError
from factorgraph_cal.io.atomic import OutputPathError
from factorgraph_cal.io.results import ResultsError
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.runs.engines import EngineError
from factorgraph_cal.simulation.simulate import ConfigError, preset_names
from factorgraph_cal.sky.astrometry import AstrometryError


@contextmanager
def _sigterm_interrupts():
    """While inside (all of ``main``), SIGTERM (a job scheduler's or a kill's) ends a run as Ctrl-C does:
    pending jobs are cancelled, staging directories removed, the lock released (finished outputs stay and
    --skip-done resumes). The previous handler is restored on leaving."""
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
    c.add_argument("--selection", choices=SELECTIONS, default="brightest",
                   help="which R stars: 'brightest' — the R brightest of the cameras together (the published rule; "
                        "default); 'balanced' — the cameras take turns, each one's brightest first, so that the R "
                        "stars span every camera that sees stars")


def add_calibration_arguments(c) -> None:
    """The calibration options, shared by calibrate, batch and montecarlo."""
    c.add_argument("--mode", choices=("joint", "sequential"), default="joint",
                   help="joint: one graph (default); sequential: intrinsics per camera first, then orientations")
    c.add_argument("--model", choices=("full", "paper"), default="full", help="astrometry model (default full)")
    c.add_argument("--noise-model", choices=("brightness", "single"), default="brightness",
                   help="star noise: by brightness per camera (default; a variance per 1-mag class), or one "
                        "level for all stars")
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
    c.add_argument("--no-imu", action="store_true",
                   help="a session with an IMU: calibrate the cameras only (default: R_vf_mf and the gyro bias too)")
    c.add_argument("--imu-mode", choices=("joint", "two-stage"), default="joint",
                   help="joint: the gyro factors in the cameras' graph (default); two-stage: the cameras first, "
                        "then R_vf_mf and the gyro bias from the frames' attitude increments and covariances")
    c.add_argument("--imu-preintegration", choices=("numpy", "gtsam"), default="numpy",
                   help="the gyros' preintegration: numpy (default; GTSAM's equations over the whole night at once, "
                        "equal to GTSAM's to 1e-12) or GTSAM's PreintegratedRotation/AhrsMeasurements per sample")
    c.add_argument("--imu-weak-arcsec", type=_number_in(0, 1e6, what="a sigma in arc-seconds"), default=10.0,
                   metavar="ARCSEC", help="name an axis of R_vf_mf whose sigma is above this (default 10″)")
    c.add_argument("--rig", choices=("auto", "constant", "temperature", "time"), default="auto",
                   help="the rig over the night: auto (default: temperature where the session records one that "
                        "changes, else constant unless the adequacy tests find a change, then time); constant; "
                        "temperature (F and each camera's orientation linear in the rig's temperature); time "
                        "(the same, quadratic in time: per hour and per hour²)")
    c.add_argument("--time-offsets", choices=("auto", "estimate", "hold"), default="auto",
                   help="each non-reference camera's clock offset (mid-exposure − frame time): auto (default: "
                        "estimated on a night of ≥ 2 positions, where it is observable; held on one position), "
                        "estimate, or hold at session.toml's time_offset_s")
    c.add_argument("--allow-unestimated", action="store_true",
                   help="a camera its stars do not determine is marked \"estimated\": false (its prior) instead of exit 2")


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
    add_quiet_argument(p)


def add_quiet_argument(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress messages")


def add_preset_arguments(p, help: str) -> None:
    """The simulation configuration (simulate, montecarlo): a preset and a TOML file overriding it."""
    p.add_argument("--preset", default="paper", choices=preset_names(), help=help)
    p.add_argument("--config", type=Path, help="TOML file whose tables override the preset's")


def _command(sub, name: str, func, help: str, description: str, session: str | None = None,
             output: str | None = None, calibration: bool = False) -> argparse.ArgumentParser:
    """The parser of ``fgcal NAME``, which runs ``func(args)``; its first arguments, where given, the session
    directory (``session`` their help), ``--calibration`` (results.json) and ``-o/--output`` (``output``)."""
    p = sub.add_parser(name, help=help, description=description)
    p.set_defaults(func=func)
    if session is not None:
        p.add_argument("session", type=Path, help=session)
    if calibration:
        p.add_argument("--calibration", type=Path, required=True, help="results.json of fgcal calibrate")
    if output is not None:
        p.add_argument("-o", "--output", type=Path, help=output)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fgcal",
        description="Calibrate a multi-camera star sensor from a recorded night session.",
    )
    parser.add_argument("--version", action="version", version=f"fgcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _command(sub, "info", cmd_info, "validate a session and summarize it",
             "Validate a session directory (docs/session-format.md) and summarize it: cameras, frames, time "
             "span, detections and identified fraction per camera.", session="the session directory")
    add_init_parser(sub)

    sim = _command(sub, "simulate", cmd_simulate, "simulate a session with known truth",
                   "Simulate a calibration session of the real sky (Hipparcos, full astrometry) with known truth "
                   "(truth.toml), and write it in the session format.")
    sim.add_argument("output", type=Path, help="the new session directory (new, empty, or an earlier fgcal session output, whose files are replaced)")
    add_preset_arguments(sim, "named configuration (default: paper, the published experiment)")
    sim.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (default 0); same seed, same session (the same bytes on one platform)")
    sim.add_argument("--images", action="store_true", help="also render 16-bit FITS frames")
    add_unit_argument(sim)
    add_quiet_argument(sim)

    c = _command(sub, "calibrate", cmd_calibrate, "calibrate the cameras' orientations and intrinsics",
                 "Estimate every camera's orientation relative to the reference camera (VF) and its intrinsics "
                 "from the identified stars of a session, with a GTSAM factor graph solved by "
                 "Levenberg–Marquardt, and their joint covariance.", session="the session directory",
                 output="output directory (default: SESSION-calibration/ beside it)")
    add_calibration_arguments(c)
    c.add_argument("--no-report", action="store_true", help="do not write OUT/report.html (fgcal report OUT later)")
    c.add_argument("--rrd", type=Path, metavar="FILE",
                   help="also save a rerun recording of the residuals (e.g. OUT/session.rrd; fgcal view OUT)")
    c.add_argument("--strict", action="store_true",
                   help="for scripts: exit 1 (outputs still written) when the calibration did not converge or "
                        "its verdict is inadequate")
    add_quiet_argument(c)

    rp = _command(sub, "report", cmd_report, "write report.html of a calibration output directory",
                  "Plots and tables of a calibration (results.json and residuals.csv of fgcal calibrate; figures "
                  "2 and 3 of fgcal study when OUT/study/ holds them) into OUT/report.html, self-contained.")
    rp.add_argument("output_dir", type=Path, metavar="OUT", help="output directory of fgcal calibrate")
    add_quiet_argument(rp)

    v = _command(sub, "view", cmd_view, "open the rerun recording of a calibration",
                 "Open OUT/session.rrd (or an .rrd file) in the rerun viewer where a display exists; otherwise "
                 "serve it on localhost and print the address to open.")
    v.add_argument("target", type=Path, metavar="OUT|FILE.rrd")
    v.add_argument("--web", action="store_true", help="serve to a web browser even where a display exists")
    v.add_argument("--port", type=_int_at_least(1, 65534),
                   help="serve the web viewer on PORT and its data (gRPC) on PORT+1, the two ports to forward "
                        "through an SSH tunnel (default: two free ones)")

    d = _command(sub, "detect", cmd_detect, "detect and identify the stars of a session's images",
                 "Detect stars in images/<camera>/<frame>.*, identify them (tetra3rs lost in space, then "
                 "tracking frame to frame with the Earth's rotation), and write a new session whose "
                 "detections.csv has star_id. The input is never modified.",
                 session="the session directory with images/<camera>/<frame> files",
                 output="the new session (default: SESSION-detected beside it)")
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
    add_quiet_argument(d)

    a = _command(sub, "attitude", cmd_attitude, "per-frame attitude of the calibrated virtual camera",
                 "Attitude R_enu_vf of every frame from the pooled stars of the calibrated cameras (Wahba), with "
                 "its 1σ from the error model P_θ, to CSV.", session="the session directory that was calibrated",
                 calibration=True, output="CSV file (default: attitude.csv beside results.json)")
    a.add_argument("--cameras", help="comma-separated camera ids (default: all calibrated cameras)")
    a.add_argument("--brightest", type=_int_at_least(2), metavar="R",
                   help="use R stars, the brightest first (see --selection)")
    add_selection_argument(a)

    st = _command(sub, "study", cmd_study, "the published camera-configuration study",
                  "For every non-empty subset of cameras and R = 4 … 17 brightest stars: the attitude error "
                  "against the calibrated per-frame attitude, study.csv and the figures 2 and 3 of the source.",
                  session="the session directory that was calibrated", calibration=True,
                  output="output directory (default: study/ beside results.json)")
    add_selection_argument(st)
    st.add_argument("--reference", choices=REFERENCES, default="calibrated",
                    help="what θ_X is measured against: 'calibrated' — the calibrated per-frame attitude ψ_n "
                         "(the published study; default); 'truth' — a simulated session's true attitudes, the one "
                         "constant rotation between the true and the estimated VF removed (truth.toml needed)")
    add_quiet_argument(st)
    add_compare_parser(sub)
    add_evaluate_parser(sub)

    b = _command(sub, "batch", cmd_batch, "calibrate many sessions, locally or on a Dask cluster",
                 "Calibrate every SESSION as fgcal calibrate does, one job each, into DIR/<session directory "
                 "name>/ (atomically, with the completion marker batch.json); a failing session is reported and "
                 "the others go on. Closing table on stdout and DIR/batch.csv. Exit 1 if any session failed.")
    b.add_argument("sessions", type=Path, nargs="+", metavar="SESSION", help="session directories")
    b.add_argument("-o", "--output", type=Path, default=Path("batch-calibration"),
                   help="output directory (default: batch-calibration/)")
    add_engine_arguments(b)
    add_calibration_arguments(b)

    m = _command(sub, "montecarlo", cmd_montecarlo, "simulate and calibrate many seeds: actual error against predicted",
                 "Simulate and calibrate RUNS seeds of a preset (each in a temporary directory, removed after); "
                 "per camera and parameter the actual error against the truth, the predicted sigma, their ratio, "
                 "and the NEES with its chi-square bounds; montecarlo.csv, nees.csv, runs.csv, study.json and "
                 "plots in DIR. Exit 1 if any run failed.")
    add_preset_arguments(m, "simulation preset (default: paper)")
    m.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key, e.g. noise.wrong_id_fraction=0.02 (repeatable)")
    m.add_argument("--runs", type=_int_at_least(2), default=200, help="number of seeds (default 200)")
    m.add_argument("--first-seed", type=_int_at_least(0), default=1000, help="seeds are FIRST … FIRST+RUNS−1 (default 1000)")
    m.add_argument("-o", "--output", type=Path, help="output directory (default: montecarlo-PRESET/)")
    add_engine_arguments(m)
    add_calibration_arguments(m)
    return parser


def main(argv=None) -> int:
    """``fgcal``: SIGTERM is Ctrl-C from here on. The modules (GTSAM, astropy) are loaded before, when this
    one is imported: a SIGTERM then ends the process before it has begun anything."""
    try:
        with _sigterm_interrupts():
            return _main(argv)
    except KeyboardInterrupt:
        print("fgcal: interrupted", file=sys.stderr)
        return 130
    except ImportError as exc:  # an interrupt inside a deferred import (rerun, matplotlib …) surfaces so
        if isinstance(exc.__context__, KeyboardInterrupt):
            print("fgcal: interrupted", file=sys.stderr)
            return 130
        raise


def _main(argv) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.showwarning = _print_warning
    try:
        return args.func(args)
    except (SessionError, ConfigError, AstrometryError, CalibrationError, EngineError, OutputPathError,
            ResultsError, OutputError, TruthError) as exc:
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
