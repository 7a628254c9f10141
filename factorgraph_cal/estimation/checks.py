"""Checks of a calibration's outcome (issue 18): is every camera estimated, which estimates conflict with
their priors (and look like swapped labels), the problem without frames that were left out, and the
warning for misidentified stars that plain least squares lets drag the solution.

The rule for "estimated" (docs/calibration.md, *A camera is estimated or the run says so*): a
non-reference camera needs at least ``3`` usable stars (its rotation) ``+ 5`` when its intrinsics are
free, in at least ``MIN_SHARED_FRAMES`` frames that the reference camera fixes (≥ 2 usable stars of the
reference camera there); usable: in the graph (after the zenith limit and the exclusions) with a final
robust weight ≥ ``USABLE_WEIGHT``.  Otherwise its orientation is its prior, not a result.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factorgraph_cal.constants import MAD_SIGMA
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation.estimator import GROSS_OUTLIER_FACTOR, fit
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations

USABLE_WEIGHT = 0.5  # a star that kept at least half its weight counts as usable
MIN_ROTATION_STARS = 3  # 3 rotation parameters, 2 equations per star: ≥ 3 stars for a redundant, non-collinear fit
MIN_SHARED_FRAMES = 2  # one frame's image motion would be taken for the camera's orientation
MIN_REFERENCE_STARS = 2  # a frame the reference camera fixes: ≥ 2 usable stars of it
MAX_REFITS = 3  # rounds of leaving out frames whose every star was rejected, before the error stands
PRIOR_CONFLICT_SIGMA = 5.0  # an estimate farther than this from its prior (in the prior's σ) is a conflict
SWAP_SIGMA = 3.0  # each estimate within this many nominal σ of the other's nominal: swapped labels


def count(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless n is 1 ("1 camera", "3 frames")."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def unidentified_note(session) -> str:
    """What to say of a session's detections without star_id: a session whose images were detected in
    this run (images, no detections.csv on disk) has nothing left for fgcal detect to do."""
    path = getattr(session, "path", None)
    on_disk = path is not None and (Path(path) / "detections.csv").is_file()
    if session.images and not on_disk:
        return "not used: the detection in this run could not identify them"
    if session.images:
        return "not used; run fgcal detect to identify"
    return "not used; the session has no images to identify them in"


@dataclass
class Support:
    """A camera's stars, by what holds its orientation: in the graph, usable (weight ≥ USABLE_WEIGHT),
    usable in frames the reference camera fixes, and in how many such frames; the stars it needs."""

    camera: str
    n_stars: int
    n_usable: int
    n_shared: int
    n_shared_frames: int
    n_needed: int
    reference: bool = False

    @property
    def estimated(self) -> bool:
        return self.reference or (self.n_shared >= self.n_needed and self.n_shared_frames >= MIN_SHARED_FRAMES)

    def why_not(self, reference_id: str) -> str:
        """Why the camera is not estimated, with the counts."""
        return (f"camera {self.camera} is not estimated: {self.n_shared} usable stars in {self.n_shared_frames} "
                f"frames fixed by the reference camera {reference_id} (≥ {MIN_REFERENCE_STARS} of its usable stars "
                f"there), at least {self.n_needed} in {MIN_SHARED_FRAMES} frames needed "
                f"({MIN_ROTATION_STARS} for its rotation"
                f"{f' + {self.n_needed - MIN_ROTATION_STARS} for its intrinsics' if self.n_needed > MIN_ROTATION_STARS else ''}); "
                f"of its {self.n_stars} stars in the graph {self.n_stars - self.n_usable} were rejected by the robust "
                f"loss (weight < {USABLE_WEIGHT:g}) and {self.n_usable - self.n_shared} are in frames the reference "
                "camera does not fix")


def camera_support(problem: gr.Problem, weights: dict, free_intrinsics: bool) -> list[Support]:
    """Support of every camera (problem order) from the final robust ``weights`` per (frame, camera) block."""
    ref = problem.reference
    usable = {key: int(np.sum(np.asarray(w) >= USABLE_WEIGHT)) for key, w in weights.items()}
    fixed = {n for (n, i), k in usable.items() if i == ref and k >= MIN_REFERENCE_STARS}
    needed = MIN_ROTATION_STARS + (cm.CAMERA_MODEL.dim if free_intrinsics else 0)
    out = []
    for i, cid in enumerate(problem.camera_ids):
        keys = [key for key in problem.blocks if key[1] == i]
        shared = [key for key in keys if key[0] in fixed and usable.get(key, 0) > 0]
        out.append(Support(cid, sum(len(problem.blocks[k]) for k in keys), sum(usable.get(k, 0) for k in keys),
                           sum(usable[k] for k in shared), len(shared), needed, i == ref))
    return out


def estimated_cameras(problem: gr.Problem, weights: dict, free_intrinsics: bool, allow_unestimated: bool) -> list[bool]:
    """Per camera whether its stars determine it (camera_support); one that is not is a CalibrationError
    naming it and the counts, unless ``allow_unestimated`` (then a CalibrationWarning)."""
    support = camera_support(problem, weights, free_intrinsics)
    ref_id = problem.camera_ids[problem.reference]
    for sup in support:
        if sup.estimated:
            continue
        if not allow_unestimated:
            raise CalibrationError(f"{sup.why_not(ref_id)}; allow it with --allow-unestimated (Options."
                                   "allow_unestimated) to write the other cameras' results with it marked")
        warnings.warn(CalibrationWarning(f"{sup.why_not(ref_id)}; it is marked \"estimated\": false, its values "
                                         "are its prior"), stacklevel=4)
    return [sup.estimated for sup in support]


def cameras_without_stars(camera_ids: list, allow_unestimated: bool) -> None:
    """A camera left with no usable identified star is not calibrated: a CalibrationError naming it (as one
    with too few stars, estimated_cameras), unless ``allow_unestimated`` (then a CalibrationWarning; it is
    written marked \"estimated\": false with its priors, with_starless_cameras)."""
    if not camera_ids:
        return
    names = ", ".join(camera_ids)
    what = (f"camera{'s' if len(camera_ids) > 1 else ''} {names} {'have' if len(camera_ids) > 1 else 'has'} no usable "
            "identified detection (none in detections.csv, or all beyond the zenith limit or duplicates)")
    if not allow_unestimated:
        raise CalibrationError(f"{what}: not estimated; allow it with --allow-unestimated (Options.allow_unestimated) "
                               "to write the other cameras' results with it marked")
    warnings.warn(CalibrationWarning(f"{what}: marked \"estimated\": false, its values are its prior"), stacklevel=3)


def prior_covariance(cam) -> np.ndarray:
    """A camera's prior as a covariance over [rotation (3), intrinsics]: ``diag(σ_nominal², σ_p²)`` (rad², …)."""
    sig = np.concatenate([np.full(3, np.radians(cam.nominal_sigma_deg)), np.asarray(cam.intrinsics_sigma, dtype=float)])
    return np.diag(sig ** 2)


def with_starless_cameras(session, cams: list, starless: list, make) -> list:
    """``cams`` (the calibrated cameras' results) with a ``make(camera)`` result for each camera of ``starless``,
    in the session's camera order."""
    if not starless:
        return cams
    have = {c.id: c for c in cams}
    return [have[cid] if cid in have else make(session.camera(cid)) for cid in session.camera_ids
            if cid in have or cid in starless]


def sigmas(x: float) -> str:
    """A count of σ for a message: one decimal up to 10 000, then 3 significant digits ("1e+300σ", not 300 digits)."""
    return f"{x:.1f}" if abs(x) < 1e4 else f"{x:.3g}"


def _angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.linalg.norm(rotations.log_so3(R_a.T @ R_b)))


def prior_conflicts(problem: gr.Problem, R_vf_cam: list, p: list, estimated: list, free_intrinsics: bool) -> list[str]:
    """One message per camera whose estimate lies beyond PRIOR_CONFLICT_SIGMA of its prior: the
    orientation's angle from its nominal against nominal_sigma_deg, each intrinsic against its sigma
    (when estimated; a zero sigma holds it); with a note when two cameras' estimates each lie within
    SWAP_SIGMA of the other's nominal (or a camera's of the inverse of its own, for a swap with the
    reference camera, whose VF it then defines): their labels look swapped."""
    ref, cid = problem.reference, problem.camera_ids
    nominal, sigma = problem.nominal_R_vf_cam, problem.nominal_sigma_rad
    out = []
    for i in range(problem.n_cameras):
        if not estimated[i]:
            continue
        parts = []
        if i != ref:
            angle = _angle_rad(nominal[i], R_vf_cam[i])
            if angle > PRIOR_CONFLICT_SIGMA * sigma[i]:
                parts.append(f"orientation {np.degrees(angle):.3f}° from its nominal, {sigmas(angle / sigma[i])}σ of "
                             f"nominal_sigma_deg {np.degrees(sigma[i]):g}")
        if free_intrinsics:
            for k, name in enumerate(cm.CAMERA_MODEL.names):
                s0 = problem.prior_p_sigma[i, k]
                if s0 > 0 and abs(p[i][k] - problem.prior_p[i, k]) > PRIOR_CONFLICT_SIGMA * s0:
                    parts.append(f"{name} {p[i][k]:.6g} is {sigmas(abs(p[i][k] - problem.prior_p[i, k]) / s0)}σ from its "
                                 f"prior {problem.prior_p[i, k]:.6g} ± {s0:.3g}")
        if not parts:
            continue
        swapped = [cid[j] for j in range(problem.n_cameras) if j not in (i, ref) and i != ref and estimated[j]
                   and _angle_rad(nominal[j], R_vf_cam[i]) <= SWAP_SIGMA * sigma[j]
                   and _angle_rad(nominal[i], R_vf_cam[j]) <= SWAP_SIGMA * sigma[i]]
        check = "check the camera column of detections.csv and session.toml"
        note = (f"; its estimate and {' and '.join(swapped)}'s each lie within {SWAP_SIGMA:g} nominal σ of the "
                f"other's nominal orientation: the camera labels look swapped ({check})" if swapped else "")
        if i != ref and _angle_rad(nominal[i].T, R_vf_cam[i]) <= SWAP_SIGMA * sigma[i]:
            note += (f"; its estimate lies within {SWAP_SIGMA:g} nominal σ of the inverse of its nominal orientation: "
                     f"its label and the reference camera {cid[ref]}'s look swapped ({check})")
        out.append(f"camera {cid[i]}: the estimate conflicts with its prior — {'; '.join(parts)}{note}")
    return out


def without_frames(problem: gr.Problem, frame_numbers) -> gr.Problem:
    """The problem without the given session frame numbers (its blocks renumbered)."""
    drop = {int(f) for f in frame_numbers}
    keep = [n for n in range(problem.n_frames) if int(problem.frame_numbers[n]) not in drop]
    new_n = {n: k for k, n in enumerate(keep)}
    return dataclasses.replace(
        problem, frame_numbers=problem.frame_numbers[keep],
        blocks={(new_n[n], i): b for (n, i), b in problem.blocks.items() if n in new_n},
        block_rows={(new_n[n], i): r for (n, i), r in problem.block_rows.items() if n in new_n})


def fit_leaving_out_frames(problem: gr.Problem, gopt: gr.GraphOptions, say, **fit_options):
    """``fit``; when every star of some frames was rejected as a gross outlier (the estimator's
    CalibrationError with ``frames_rejected``), those frames are left out with a CalibrationWarning
    naming them and the fit runs again without them (at most MAX_REFITS times; never every frame).
    Returns (problem, fit, the session frame numbers left out)."""
    left_out: list = []
    # with the IMU in the graph its gyros can pull a frame off its stars: say so, not only the stars
    imu_hint = ("; the IMU's factors are in the graph too: if --no-imu keeps these frames, the gyros pull them off "
                "their stars (check session.toml [imu] and imu.csv)"
                if any(getattr(fam, "name", "") == "imu" for fam in fit_options.get("families", ())) else "")
    for attempt in range(MAX_REFITS + 1):
        try:
            return problem, fit(problem, gopt, say=say, **fit_options), left_out
        except CalibrationError as exc:
            dead = getattr(exc, "frames_rejected", None)
            if not dead or attempt == MAX_REFITS or len(dead) >= problem.n_frames:
                if dead and imu_hint:
                    raise CalibrationError(f"{exc}{imu_hint}") from None
                raise
        shown = ", ".join(map(str, dead[:10])) + (" …" if len(dead) > 10 else "")
        warnings.warn(CalibrationWarning(
            f"{count(len(dead), 'frame')} left out ({shown}): every star was rejected as a gross outlier (residual "
            "beyond 10 × the robust threshold), so the frame's attitude is undetermined; the calibration is fitted "
            f"again without it; check those frames' time stamps and identifications{imu_hint}"), stacklevel=3)
        say(f"fitting again without {count(len(dead), 'frame')} whose every star was rejected: {shown}")
        left_out += dead
        problem = without_frames(problem, dead)
    raise AssertionError("unreachable")


def warn_gross_outliers_in_least_squares(f, problem, det, how: str = "least squares without the robust loss",
                                          advice: str = "calibrate with the robust loss (without --no-robust)") -> None:
    """Plain least squares (--no-robust), or a Huber threshold so wide that it is (--robust), lets a
    misidentified star, hundreds of pixels off, drag the whole solution; warn with their number and the
    worst, naming frame, camera and star. Only stars that kept more than half their weight count."""
    keys = list(f.residuals_after)
    e = np.concatenate([f.residuals_after[k] for k in keys])
    r = np.linalg.norm(e, axis=1)
    ok = np.isfinite(r)
    if not ok.any():
        return
    threshold = 4.0 * MAD_SIGMA * float(np.median(np.abs(e[ok])))
    if threshold <= 1e-9:  # noise-free data: no scale to judge by
        return
    weight = np.concatenate([f.weights[k] for k in keys])
    gross = ok & (r > GROSS_OUTLIER_FACTOR * threshold) & (weight > 0.5)
    if not gross.any():
        return
    rows = np.concatenate([problem.block_rows[k] for k in keys])
    worst = int(rows[np.nanargmax(np.where(ok, r, -np.inf))])
    warnings.warn(CalibrationWarning(
        f"{how}: {int(gross.sum())} stars with full weight have residuals beyond "
        f"{GROSS_OUTLIER_FACTOR:.0f} × 4 × the MAD sigma of the residuals ({GROSS_OUTLIER_FACTOR * threshold:.2f} px) — the largest "
        f"{float(np.nanmax(r[ok])):.0f} px, frame {int(det.frame[worst])} camera {det.camera[worst]} "
        f"{det.star_id[worst]} — and drag the solution (sigma0 {f.scale * np.sqrt(f.variance_factor):.1f}); "
        f"check those identifications, or {advice}"), stacklevel=2)
