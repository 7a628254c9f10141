"""Every calibration ends with a verdict (method.md §11): the adequacy tests of its model on its own
data — the residual structure over the sensor and in time (adequacy.py, on the detection record's
stars used at full weight) and the cross-validation of the night's halves (cross_validation.py) — and
adequacy.verdict's Bonferroni rule over all of them.

Over the sensor, the patterns the calibration fits are removed before the test (adequacy.sensor_structure's
``fitted``): a shift (each camera's orientation, the reference camera's through the frame attitudes) and a
roll always; the radial scale and distortion where the intrinsics are estimated.  In time, scale and
rotation about the boresight are tested (the per-(frame, camera) image-motion tilts absorb each frame's
shift); with the temperature model, the drift is tested against the temperature.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from factorgraph_cal.errors import CalibrationWarning

from factorgraph_cal.estimation import adequacy as aq
from factorgraph_cal.estimation import cross_validation as cv
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation.solve import IndeterminateError


def adequacy_of(session, problem, f, detections, say=None, night=None) -> aq.Verdict:
    """The verdict of a fit ``f`` of ``problem`` with its detection record ``detections`` (``night``: the
    cross_validation.Night of the fit, when the caller made it already)."""
    say = say or (lambda m: None)
    ids = list(problem.camera_ids)
    det = detections
    use = (det.status == "used") & np.isfinite(det.sigma_px) & (det.weight >= 1.0) & np.isin(det.camera, ids)
    use &= np.isfinite(det.ex_px) & np.isfinite(det.ey_px)
    cam_idx = np.array([ids.index(c) for c in det.camera[use]], dtype=np.int64)
    sensor = problem.sensor_px
    p = np.array([f.values.atVector(gr.K(i)) if f.options.free_intrinsics else f.options.fixed_p[i] for i in range(problem.n_cameras)])
    temperature = None
    if problem.has_rig and problem.rig.kind == "temperature":
        u = problem.rig.u
        temperature = np.array([u.get((int(fr), ids.index(c)), 0.0) for fr, c in zip(det.frame[use], det.camera[use])])
    fitted = ("shift", "rotation") + (("radial",) if f.options.free_intrinsics else ())
    tests, notes = [], []
    args = (cam_idx, det.x_px[use], det.y_px[use], det.ex_px[use], det.ey_px[use], det.sigma_px[use], sensor)
    if len(cam_idx):
        s = aq.sensor_structure(*args, camera_ids=ids, x0_px=p[:, 1], y0_px=p[:, 2], fitted=fitted)
        t = aq.time_structure(cam_idx, det.t_s[use], *args[1:], camera_ids=ids, x0_px=p[:, 1], y0_px=p[:, 2],
                              temperature_c=temperature)
        tests += list(s.tests) + list(t.tests)
        notes += list(s.notes) + list(t.notes)
    try:
        cvt = cv.halves_test(problem, f, {c.id: c for c in session.cameras}, night)
    except (IndeterminateError, np.linalg.LinAlgError, RuntimeError) as exc:
        # a half the stars do not determine (its frames' attitudes, a camera seen in one half only): the verdict
        # is still given by the other tests, and says why this one is missing
        cvt = []
        notes.append(f"cross-validation not made: a half of the night does not determine the calibration "
                     f"({type(exc).__name__}: {exc})")
    if not cvt:
        notes.append(f"cross-validation not made: a half of the night has fewer than {cv.MIN_FRAMES_PER_HALF} frames "
                     f"or fewer than {cv.MIN_STARS_PER_CAMERA_HALF} stars of a camera")
    tests += cvt
    if len(cam_idx):  # the residuals against the stated centroid noise (the tests above are against the estimated)
        tests.append(aq.noise_level_test(float(f.scale * np.sqrt(f.variance_factor)), 2 * problem.n_stars()))
    return aq.verdict(tests, notes=notes)


def positions_of(session, problem, f, night=None) -> list[dict]:
    """Each position calibrated alone (cross_validation.per_position), for the report; [] when the
    night has one position, or a position the stars do not determine alone."""
    try:
        return cv.per_position(problem, f, session, night)
    except (IndeterminateError, np.linalg.LinAlgError, RuntimeError):
        return []


def verdict_json(session, problem, f, detections, say=None) -> dict:
    """results.json's ``adequacy``: the verdict with its tests (adequacy_of) and each position calibrated
    alone (positions_of), the night's parts started from one cross_validation.Night."""
    say = say or (lambda m: None)
    t = time.perf_counter()
    night = cv.Night.of(problem, f)  # the parts' common start, made once
    v = adequacy_of(session, problem, f, detections, say, night)
    out = v.to_json()
    out["positions"] = positions_of(session, problem, f, night)
    noisy = next((t for t in v.failed if t.name == "noise_level"), None)
    if noisy is not None:  # never "converged" silently: said on the terminal too, however quiet
        warnings.warn(CalibrationWarning(f"the calibration is inadequate — {noisy.what}: misidentified stars or "
                                         "wrong centroids; check the star ids and the centroids of detections.csv"),
                      stacklevel=3)
    say(f"adequacy: {v.verdict} ({len(v.tests)} tests, {len(v.failed)} failed; each of "
        f"{len(out['positions'])} positions calibrated alone for the report; {time.perf_counter() - t:.1f} s)")
    return out


CHANGE_TESTS = ("time_structure", "time_drift", "cross-validation")


def found_a_change(adequacy: dict | None) -> bool:
    """Whether an inadequate verdict's failed tests say the calibration changes during the night."""
    if not adequacy or adequacy["verdict"] != "inadequate":
        return False
    level = adequacy["level"]
    return any(t["name"].startswith(CHANGE_TESTS) and t["log10_p_value"] < np.log10(level) for t in adequacy["tests"])
