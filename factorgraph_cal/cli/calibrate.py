"""``fgcal calibrate``, ``fgcal report``, ``fgcal view``: a calibration and its inspection.

The calibration carries its detection record (``Calibration.detections``, estimation/detections.py),
written as residuals.csv; ``fgcal report`` and the recording read it, nothing recomputes the astrometry.
"""

from __future__ import annotations

import json
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from factorgraph_cal.analysis.virtual_camera import attitude_accuracy
from factorgraph_cal.cli.common import EXIT_FAILURE, EXIT_OK, _count, _kept_note, _say, printable
from factorgraph_cal.estimation.calibrate import Options, calibrate
from factorgraph_cal.inspection import files as inspection  # residuals.csv, report.html, the --rrd recording
from factorgraph_cal.inspection import gyro, report, viz
from factorgraph_cal.io.atomic import (
    refuse_input_overlap,
    staged_file,
)
from factorgraph_cal.io.outputs import OutputDir
from factorgraph_cal.io.results import calibration_files, results_dict
from factorgraph_cal.io.summary import left_out_text
from factorgraph_cal.runs.batch import load_for_calibration


def default_output(session_dir: Path) -> Path:
    p = Path(session_dir).resolve()
    return p.parent / f"{p.name}-calibration"


def calibration_options(args):
    """The calibrate.Options of the shared calibration arguments (calibrate, batch, montecarlo)."""
    return Options(mode=args.mode, model=args.model, fix_intrinsics=args.fix_intrinsics,
                   robust=not args.no_robust, robust_px=args.robust, image_motion=not args.no_image_motion,
                   zenith_limit_deg=args.zenith_limit, refraction=not args.no_refraction,
                   allow_unestimated=getattr(args, "allow_unestimated", False),
                   noise_model=getattr(args, "noise_model", "brightness"), imu=not getattr(args, "no_imu", False),
                   imu_mode=getattr(args, "imu_mode", "joint"), imu_weak_arcsec=getattr(args, "imu_weak_arcsec", 10.0),
                   imu_preintegration=getattr(args, "imu_preintegration", "numpy"),
                   rig=getattr(args, "rig", "auto"), time_offsets=getattr(args, "time_offsets", "auto"))


OUTPUT_FILES = ("results.json", "summary.txt", "camchain.yaml", "log.txt", "residuals.csv", "gyro_residuals.csv",
                "report.html")  # gyro_residuals.csv: a session with an IMU only


def _record_line(cal) -> str:
    """The detection record in one line, in the summary's counts (io/summary.py star_accounting): used at
    full weight, and the rest by why."""
    acc = cal.detections.accounting()
    res = {"excluded": {"beyond_zenith_limit": [], "duplicate_star_ids": []}, "n_observations": cal.n_observations,
           "n_outliers": len(cal.outliers), "detections": acc}
    mis, in_fit = acc["by_status"].get("misidentified", 0), acc["misidentified_in_fit"]
    note = f" (of the misidentified, {mis - in_fit} left out before the fit, {in_fit} in it)" if mis else ""
    return f"detections: {left_out_text(res)}{note}"


def cmd_calibrate(args) -> int:
    """Calibrate a session: orientations of the cameras in VF and their intrinsics."""
    say = _say(args)
    t0 = time.perf_counter()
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
        say(_record_line(cal))
        if all(c.estimated for c in cal.cameras):  # the summary opens with the virtual camera's accuracy
            cal.virtual_camera = attitude_accuracy(results_dict(cal), session, cal.detections)
        files = calibration_files(cal)
        for name, text in files.items():
            od.write(name, text)
        unestimated = [c.id for c in cal.cameras if not c.estimated]
        if unestimated and not args.no_report:  # the report's tables need every camera's sigmas
            say(f"report.html not written: {', '.join(unestimated)} not estimated (no sigmas to show)")
        written = list(files) + inspection.write(od, session, cal, files["results.json"],
                                                 report=not args.no_report and not unestimated,
                                                 rrd_file=rrd_file, say=say)
        od.commit()
        _kept_note(od, say)
    print(printable(files["summary.txt"]), end="")
    print(f"wrote {out}/{', '.join(written + [rrd_inside] * bool(rrd_inside))} "
          f"(calibration {cal.seconds:.1f} s, total {time.perf_counter() - t0:.1f} s after start-up)")
    if args.rrd is not None and not rrd_inside:
        print(f"wrote {args.rrd}")
    return _strict_exit(args, json.loads(files["results.json"]))


def _strict_exit(args, res: dict) -> int:
    """``--strict``: exit 1 (after writing everything) for a calibration that did not converge or that the
    verdict finds inadequate; NOT TESTED (too few stars for the tests) passes."""
    if not getattr(args, "strict", False):
        return EXIT_OK
    wrong = ([] if res.get("converged", True) else ["not converged"]) + (
        ["inadequate"] if (res.get("adequacy") or {}).get("verdict") == "inadequate" else [])
    if wrong:
        print(f"fgcal: --strict: the calibration is {' and '.join(wrong)} (see the summary's verdict); exit 1",
              file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK


def cmd_report(args) -> int:
    """report.html of a calibration output directory (results.json, residuals.csv, gyro_residuals.csv, study
    figures)."""
    say = _say(args)
    out = Path(args.output_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such output directory; expected the output of fgcal calibrate")
    res, table = report.load_output(out)  # what is wrong in results.json or residuals.csv, said first
    gyro_residuals = gyro.load(out, res)  # and in gyro_residuals.csv (None without an IMU)
    with OutputDir(out, "calibration", names=[report.REPORT_FILE], say=say) as od:
        od.write(report.REPORT_FILE, report.build_html(res, table, out, say, gyro=gyro_residuals))
        od.commit(keep=True)
    print(f"wrote {out / report.REPORT_FILE}")
    return EXIT_OK


def cmd_view(args) -> int:
    """Open a calibration's rerun recording (native viewer, or served on localhost without a display)."""
    return viz.view(args.target, web=args.web, web_port=args.port)
