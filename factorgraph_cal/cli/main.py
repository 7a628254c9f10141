"""The ``fgcal`` command (also ``python -m factorgraph_cal``): the parser and the error handling.

Exit status: 0 success, 2 invalid input (one line on stderr, no traceback),
1 an unexpected failure.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from factorgraph_cal import __version__
from factorgraph_cal.cli.calibrate import cmd_calibrate, cmd_report, cmd_view
from factorgraph_cal.cli.common import EXIT_BAD_INPUT, _print_warning, printable
from factorgraph_cal.cli.info import cmd_info
from factorgraph_cal.cli.runs import cmd_batch, cmd_montecarlo
from factorgraph_cal.cli.sessions import cmd_detect, cmd_simulate
from factorgraph_cal.cli.virtual import cmd_attitude, cmd_study
from factorgraph_cal.io.atomic import (
    OutputPathError,
)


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
    from factorgraph_cal.analysis.virtual_camera import SELECTIONS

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

    from factorgraph_cal.simulation.simulate import preset_names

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
    from factorgraph_cal.analysis.study import REFERENCES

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
    from factorgraph_cal.estimation.calibrate import CalibrationError
    from factorgraph_cal.inspection.residuals import OutputError
    from factorgraph_cal.io.results import ResultsError
    from factorgraph_cal.io.tables import SessionError
    from factorgraph_cal.runs.engines import EngineError
    from factorgraph_cal.simulation.simulate import ConfigError
    from factorgraph_cal.sky.astrometry import AstrometryError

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
