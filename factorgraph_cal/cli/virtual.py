"""``fgcal attitude`` and ``fgcal study``: the calibrated virtual camera.

Both read the calibration's results.json and, on the session that was calibrated, its detection record
``residuals.csv`` beside it: the stars are the record's ``used`` ones, and the astrometry is not run
again (analysis/virtual_camera.py, frame_stars). On another session the astrometry runs once. A calibration
of other cameras (ids, sensor sizes, pixel sizes) is refused (virtual_camera.CalibrationMismatch, exit 2);
the misidentified stars left are rejected per frame (analysis/consensus.py) before any attitude.
With an IMU block in results.json, ``fgcal attitude`` also gives the IMU's attitude ``R_enu_mf`` per frame
with its σ from P_mf (analysis/imu_attitude.py).
"""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import consensus, imu_attitude, study
from factorgraph_cal.analysis.virtual_camera import VirtualCamera, attitude_of, frame_stars, sigma_arcsec
from factorgraph_cal.cli.common import EXIT_OK, _count, _kept_note, _say
from factorgraph_cal.estimation.calibrate import ypr_sigma_arcsec
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.atomic import (
    OutputPathError,
    check_single_file_target,
    refuse_input_overlap,
    staged_file,
)
from factorgraph_cal.io.outputs import OutputDir, refuse_interrupted
from factorgraph_cal.io.results import ResultsError, read_results
from factorgraph_cal.io.session import read_session
from factorgraph_cal.io.tables import SessionError


def _virtual_camera(args):
    """The session and the VirtualCamera of ``args.calibration`` (with its detection record when there)."""
    refuse_interrupted(Path(args.calibration).parent, "calibration output")
    session = read_session(args.session)
    try:
        vc = VirtualCamera.from_results(args.calibration, session)
    except (ResultsError, FileNotFoundError):
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise SessionError(args.calibration, "", f"expected the results.json of a calibration of this session: "
                                                 f"{exc}") from None
    return session, vc


REJECTED_WARN_FRACTION = 0.2  # a camera losing more of its stars than this is not misidentified, it is moved


def _screened_stars(session, vc, say) -> dict:
    """frame_stars without the misidentified stars (consensus.screen); says how many were rejected."""
    stars = consensus.screen(vc, frame_stars(session, vc, say))
    n_rej = sum(fs.n_rejected() for fs in stars.values())
    say(f"rejected {_count(n_rej, 'star')} inconsistent with their frame's attitude (misidentified), in "
        f"{_count(sum(fs.n_rejected() > 0 for fs in stars.values()), 'frame')}")
    for cid in vc.cameras:
        n_cam = sum(fs.n_rejected([cid]) + int(np.sum(fs.camera == cid)) for fs in stars.values())
        lost = sum(fs.n_rejected([cid]) for fs in stars.values())
        if n_cam and lost > REJECTED_WARN_FRACTION * n_cam:
            print(f"fgcal: warning: {lost} of {n_cam} stars of camera {cid} ({100 * lost / n_cam:.0f} %) disagree "
                  f"with their frame's attitude under the {vc.describe(session)}: far more than misidentifications "
                  "make (a few %); is the calibration this unit's, with this camera as it was mounted?",
                  file=sys.stderr)
    if stars and not any(len(fs.camera) >= 2 for fs in stars.values()):
        raise SessionError(session.path or session.name, "", f"in no frame do the stars agree on one attitude under "
                           f"the {vc.describe(session)} ({n_rej} stars rejected): the calibration's camera "
                           "orientations are not this unit's (a calibration of other cameras?)")
    return stars


ATTITUDE_HEADER_V1 = ("frame,time_utc,psi_deg,theta_deg,gamma_deg,psi_sigma_arcsec,theta_sigma_arcsec,"
                      "gamma_sigma_arcsec,sigma_arcsec,n_stars")  # before issue 18: an earlier run's file is replaced
ATTITUDE_HEADER = ATTITUDE_HEADER_V1 + ",n_rejected"
# with an IMU block: R_enu_mf = R_enu_vf R_vf_mf as ψ, ϑ, γ and the 1σ of P_mf (analysis/imu_attitude.py)
ATTITUDE_HEADER_MF = ("psi_mf_deg,theta_mf_deg,gamma_mf_deg,psi_mf_sigma_arcsec,theta_mf_sigma_arcsec,"
                      "gamma_mf_sigma_arcsec,sigma_mf_arcsec")


def cmd_attitude(args) -> int:
    """Per-frame attitude of the virtual camera, with its 1σ from P_θ, to CSV."""
    say = _say(args)
    out = args.output or Path(args.calibration).parent / "attitude.csv"
    refuse_input_overlap(out, [args.session, args.calibration], "attitude CSV", replaced_whole=False)
    check_single_file_target(out, lambda head: head.startswith(ATTITUDE_HEADER_V1.encode()), "attitude CSV")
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
    mount = imu_attitude.mount_from_results(read_results(args.calibration), args.calibration)
    print(vc.describe(session))
    stars = _screened_stars(session, vc, say)
    times = dict(zip(session.frames.frame.tolist(), session.frames.time_utc))
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(ATTITUDE_HEADER.split(",") + (ATTITUDE_HEADER_MF.split(",") if mount is not None else []))
    n_ok, sigma_mf = 0, []
    for f in sorted(stars):
        a = attitude_of(vc, stars[f], cams, args.brightest, args.selection)
        if a is None:
            continue
        R, parts, n = a
        ypr = rotations.ypr_deg_from_matrix(R)
        sig = ypr_sigma_arcsec(R, parts["total"])
        row = [f, times[f], *(f"{v:.8f}" for v in ypr), *(f"{v:.3f}" for v in sig),
               f"{sigma_arcsec(parts['total']):.3f}", n, stars[f].n_rejected(cams)]
        if mount is not None:
            R_mf, P_mf = imu_attitude.imu_attitude(R, parts["total"], mount.R_vf_mf, mount.P_x_mf,
                                                   mount.cross_covariance(parts["calibration_jacobian"]))
            sigma_mf.append(sigma_arcsec(P_mf))
            row += [*(f"{v:.8f}" for v in rotations.ypr_deg_from_matrix(R_mf)),
                    *(f"{v:.3f}" for v in ypr_sigma_arcsec(R_mf, P_mf)), f"{sigma_mf[-1]:.3f}"]
        w.writerow(row)
        n_ok += 1
    if n_ok == 0:
        need = f"{args.brightest} " if args.brightest else "2 "
        raise SessionError(args.session, "", f"no frame has {need}usable identified stars of {'+'.join(cams)} "
                                             "(nothing written)")
    with staged_file(out) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
    print(f"wrote {out}: {n_ok} of {len(session.frames)} frames with an attitude from {'+'.join(cams)}"
          + (f", {args.brightest} stars ({args.selection})" if args.brightest else ""))
    if mount is not None:
        print(f"with the IMU's attitude R_enu_mf = R_enu_vf R_vf_mf (columns *_mf): median σ "
              f"{np.median(sigma_mf):.2f}″ from P_mf = Xᵀ P_θ X + P_X + cross terms; cross terms "
              f"{mount.cross_source}")
    return EXIT_OK


STUDY_FILES = ("study.csv", "figure2.png", "figure3.png")


def cmd_study(args) -> int:
    """The published configuration study: σ_X(R) per camera subset, study.csv and figures."""
    say = _say(args)
    out = args.output or Path(args.calibration).parent / "study"
    refuse_input_overlap(out, [args.session, args.calibration], "study directory")
    with OutputDir(out, "study", names=STUDY_FILES, say=say) as od:
        session, vc = _virtual_camera(args)
        print(vc.describe(session))
        if args.reference == "truth" and session.truth is None:
            study.truth_reference(session, vc)  # refused by name before any astrometry
        say(f"study: {len(study.configurations(vc.cameras))} configurations × R = 4 … 17 over "
            f"{_count(len(session.frames), 'frame')}, selection {args.selection}, reference {args.reference}")
        stars = _screened_stars(session, vc, say)
        psi = study.reference_attitudes(vc, session, stars)
        if psi is not vc.frames:
            say("another night than the calibrated one: ψ_n is the virtual camera's attitude from all its stars")
        truth = None
        if args.reference == "truth":
            truth, d_arcsec = study.truth_reference(session, vc, psi)
            say(f"against the true attitudes; the estimated VF is {d_arcsec:.1f}″ from the true VF (removed)")
        rows, theta = study.run_study(vc, stars, selection=args.selection, truth=truth, psi=psi)
        residuals = study.star_residuals_arcsec(vc, stars, psi)
        od.write("study.csv", study.study_csv(rows))
        study.figures(rows, theta, residuals, od.stage, selection=args.selection, reference=args.reference)
        od.commit()
        _kept_note(od, say)
    table = {(r["configuration"], r["R"]): r for r in rows}
    for line in study.table_lines(rows):
        print(line)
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
