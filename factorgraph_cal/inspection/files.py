"""The inspection outputs of a calibration run (issue 8), staged with the rest of OUT so that they
appear with it or not at all: ``residuals.csv`` (what ``fgcal report`` needs beyond results.json),
``gyro_residuals.csv`` (a session with an IMU, issue 19: inspection/gyro.py), ``report.html`` and the
rerun recording of ``--rrd``.

A recording inside OUT is one of OUT's files (outputs.OutputDir); one elsewhere is written to its
own temporary beside the target (atomic.staged_file, created before the calibration runs, which
proves the place writable) and renamed only after OUT is committed.
"""

from __future__ import annotations

import json
from pathlib import Path

from factorgraph_cal.inspection import gyro as gyro_residuals
from factorgraph_cal.inspection import report as rp
from factorgraph_cal.estimation import detections as residuals
from factorgraph_cal.inspection import viz
from factorgraph_cal.estimation.detections import RESIDUALS_FILE
from factorgraph_cal.io.atomic import OutputPathError, check_single_file_target

RRD_MAGIC = b"RRF"  # every rerun recording starts so (RRF0 … RRF2)


def rrd_target(rrd, out, reserved=()) -> str | None:
    """Check ``--rrd`` before any work: the name inside OUT it takes (a file directly in OUT, not one of
    ``reserved``), or None for a recording outside OUT — whose target must not be a directory or someone
    else's file."""
    rrd = Path(rrd)
    if rrd.is_dir():
        raise OutputPathError(f"{rrd}: --rrd names a directory; give a file name (e.g. session.rrd)")
    r, o = rrd.resolve(), Path(out).resolve()
    if r == o:
        raise OutputPathError(f"{rrd}: --rrd names the output directory; give a file name (e.g. session.rrd)")
    if o in r.parents:
        if r.parent != o or r.name in reserved or r.name.startswith("."):
            raise OutputPathError(f"{rrd}: --rrd inside the output directory must be a file of its own directly "
                                  f"in it (not one of {', '.join(reserved)}, not in a subdirectory)")
        return r.name
    check_single_file_target(rrd, lambda head: head.startswith(RRD_MAGIC), "rerun recording (--rrd)")
    return None


def write(od, session, cal, results_json: str, *, report: bool = True, rrd_file=None, say=None) -> list[str]:
    """Write residuals.csv, gyro_residuals.csv (when ``cal.imu_residuals`` holds increments), report.html and the
    recording of ``cal`` (a Calibration of ``session``): into ``od`` (an outputs.OutputDir), the recording
    into ``rrd_file`` (a staging Path) when given."""
    say = say or (lambda m: None)
    say("residuals of every identified star")
    table = residuals.residual_table(session, cal)
    od.write(RESIDUALS_FILE, table.to_csv())
    names = [RESIDUALS_FILE]
    gyro = None
    if getattr(cal, "imu_residuals", None):  # None without an IMU; no increment (never in a calibration): no file
        say("residuals of every gyro increment")
        gyro = gyro_residuals.GyroResiduals.from_rows(cal.imu_residuals)
        od.write(gyro_residuals.GYRO_FILE, gyro.to_csv())
        names.append(gyro_residuals.GYRO_FILE)
    res = json.loads(results_json)  # the report shows what results.json says
    if report:
        say("report.html")
        od.write(rp.REPORT_FILE, rp.build_html(res, table, say=say, gyro=gyro))
        names.append(rp.REPORT_FILE)
    if rrd_file is not None:
        viz.record(Path(rrd_file), res, table, session, say=say, gyro=gyro)
    return names
