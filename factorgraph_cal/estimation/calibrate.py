"""Calibration: session → problem → graph → solve → results (method.md §5–6).

Steps of :func:`calibrate`:

1. apparent directions of the identified stars (astrometry, model ``full`` or ``paper``);
2. exclusions, each counted and reported: stars beyond the zenith limit, the
   same star twice in one (frame, camera) (both), frames with fewer than 3
   stars, cameras with no stars;
3. pre-flight: every non-reference camera shares frames with the reference
   camera and its stars are not degenerate;
4. initial values by Wahba (graph.py), then Levenberg–Marquardt (solve.py) inside
   an outer loop that re-estimates, until stable:
   * per-star Huber weights (IRLS on each star's 2-D residual; threshold
     ``robust_px``, default 4 × the robust residual sigma after the first solve);
   * the star-noise scale (variance factor) and the image-motion sigma σ_c by
     variance-component estimation (Förstner): ``σ_c² ← Σ_g |t̂_g|² / r_t`` with the
     priors' redundancy ``r_t = Σ_g (2 − tr P_t,g / σ_c²)``, and
     ``scale² ← scale² · χ²_stars / r_stars`` with the stars' redundancy
     ``r_stars = 2R − M − r_t``;
5. the joint marginal covariance of all cameras' [rotation, intrinsics], times
   the final variance factor ``σ̂² = (χ²_stars + χ²_t) / (2R − M)``.

The sequential mode first calibrates each camera's intrinsics alone (the same
equations with I = 1, its own per-frame attitudes), then the orientations with
the intrinsics held.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import checks
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu_calibration, imu_plausibility, imu_two_stage
from factorgraph_cal.estimation import noise
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.estimation import verdict as vd
from factorgraph_cal.estimation.noise import noise_model
from factorgraph_cal.estimation.detections import detection_table
from factorgraph_cal.estimation.estimator import (
    Fit,
    _check_every_frame_has_weight,
    _rms_px,
    block_residuals,
    fit,
)
from factorgraph_cal.estimation.factors import StarBlock
from factorgraph_cal.estimation.solve import IndeterminateError
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.session import duplicate_id_mask
from factorgraph_cal.sky import astrometry as am

__all__ = ["calibrate", "Options", "Calibration", "CameraResult", "Exclusions", "build_problem", "preflight",
           "CalibrationError", "CalibrationWarning", "fit", "Fit", "block_residuals", "_check_every_frame_has_weight",
           "ypr_sigma_arcsec"]

DEFAULT_CENTROID_SIGMA_PX = 0.1
DEFAULT_IMAGE_MOTION_ARCSEC = 1.0  # starting value of σ_c; then estimated
MIN_STARS_PER_FRAME = 3


@dataclass
class Options:
    mode: str = "joint"  # "joint" | "sequential"
    model: str = "full"  # astrometry model
    fix_intrinsics: bool = False
    robust: bool = True
    robust_px: float | None = None  # Huber threshold on a star's 2-D residual; None: 4 × robust sigma
    image_motion: bool = True
    zenith_limit_deg: float | None = None
    refraction: bool = True  # False: the site is not known precisely; refraction is skipped
    max_outer: int = 15
    families: tuple = ()  # extra factor families (e.g. IMU alignment)
    allow_unestimated: bool = False  # True: a camera its stars do not determine (checks.py) is marked, not an error
    imu: bool = True  # a session with an IMU: R_vf_mf and the gyro bias too (--no-imu: the cameras only)
    imu_mode: str = "joint"  # "joint": in the cameras' graph; "two-stage": from the calibrated frames afterwards
    imu_weak_arcsec: float = 10.0  # an axis of R_vf_mf with σ above this is named in a warning
    imu_preintegration: str = "numpy"  # imu.preintegrate's engine: "numpy" or "gtsam"
    noise_model: str = "brightness"  # the star noise: by brightness per camera, or "single" (one level for all)
    rig: str = "auto"  # rig.MODELS: "auto" | "constant" | "temperature" | "time" (a rig that changes in the night)
    time_offsets: str = "auto"  # the cameras' clock offsets: "auto" (≥ 2 positions) | "estimate" | "hold"
    adequacy: bool = True  # end with the verdict of the adequacy tests (verdict.py)


@dataclass
class Exclusions:
    beyond_zenith: list = field(default_factory=list)  # (frame, camera, star_id)
    duplicate_ids: list = field(default_factory=list)
    frames_too_few_stars: list = field(default_factory=list)  # frame numbers
    cameras_without_stars: list = field(default_factory=list)
    unidentified: int = 0
    unidentified_note: str = "not used; run fgcal detect to identify"  # checks.unidentified_note
    frames_all_rejected: list = field(default_factory=list)  # frames whose every star the robust loss rejected

    def lines(self) -> list[str]:
        def listed(frames):
            return ", ".join(map(str, frames[:10])) + (" …" if len(frames) > 10 else "")

        out = []
        if self.unidentified:
            out.append(f"{checks.count(self.unidentified, 'detection')} without star_id ({self.unidentified_note})")
        for items, noun, what in (
                (self.beyond_zenith, "star", "beyond the zenith limit excluded"),
                (self.duplicate_ids, "star", "excluded: the same id twice in one (frame, camera)"),
                (self.frames_too_few_stars, "frame", f"with fewer than {MIN_STARS_PER_FRAME} stars excluded: "
                                                     f"{listed(self.frames_too_few_stars)}"),
                (self.frames_all_rejected, "frame", "left out, every star rejected as a gross outlier: "
                                                    f"{listed(self.frames_all_rejected)}")):
            if items:
                out.append(f"{checks.count(len(items), noun)} {what}")
        if self.cameras_without_stars:
            out.append(f"cameras without identified stars excluded: {', '.join(self.cameras_without_stars)}")
        return out


# ============================================================================ problem


def build_problem(session, directions: am.StarDirections):
    """Star blocks per (frame, camera) from the identified detections, and the exclusions."""
    det = session.detections
    ex = Exclusions()
    if det is None or len(det) == 0:
        raise CalibrationError(f"session {session.name!r} has no detections; run fgcal detect first")
    ex.unidentified = int((~det.identified).sum())
    rows = directions.detection_index
    keep = ~directions.beyond_limit
    frame_of = np.asarray(det.frame)[rows].astype(np.int64)
    cam_of = np.asarray(det.camera)[rows].astype(str)
    sid_of = (np.asarray(det.star_id)[rows].astype(str) if det.star_id is not None
              else np.full(len(rows), "", dtype=str))
    for k in np.flatnonzero(directions.beyond_limit):
        ex.beyond_zenith.append((int(frame_of[k]), str(cam_of[k]), str(sid_of[k])))
    # the same id twice in one (frame, camera): both out (reported in the order of their first occurrence)
    dup = duplicate_id_mask(frame_of, cam_of, sid_of, keep)
    groups: dict = {}
    for k in np.flatnonzero(dup):
        groups.setdefault((int(frame_of[k]), str(cam_of[k]), str(sid_of[k])), []).append(k)
    for t, ks in groups.items():
        ex.duplicate_ids.extend([t] * len(ks))
    keep_before_dup = keep.copy()
    keep &= ~dup
    cam_ids = list(session.camera_ids)
    ref_id = session.reference_camera.id
    per_cam = {c: int(np.sum(keep & (cam_of == c))) for c in cam_ids}
    ex.cameras_without_stars = [c for c in cam_ids if per_cam[c] == 0]
    if ref_id in ex.cameras_without_stars:
        mine = cam_of == ref_id
        n_beyond, n_dup = int(np.sum(mine & directions.beyond_limit)), int(np.sum(mine & keep_before_dup & ~keep))
        why = [f"{n_beyond} beyond the zenith limit {directions.zenith_limit_deg:g}°" if n_beyond else "",
               f"{n_dup} duplicate ids in one (frame, camera)" if n_dup else ""]
        why = [w for w in why if w]
        raise CalibrationError(f"the reference camera {ref_id} has no usable identified stars "
                               f"({int(mine.sum())} identified" + (": " + ", ".join(why) if why else "") +
                               "): VF is defined by it")
    used_cams = [c for c in cam_ids if per_cam[c] > 0]
    # frames with too few stars (over all used cameras)
    fr, fc = np.unique(frame_of[keep], return_counts=True)
    counts = dict(zip(fr.tolist(), fc.tolist()))
    frames_sorted = [int(f) for f in session.frames.frame.tolist()]
    used_frames = [f for f in frames_sorted if counts.get(f, 0) >= MIN_STARS_PER_FRAME]
    ex.frames_too_few_stars = [f for f in frames_sorted if 0 < counts.get(f, 0) < MIN_STARS_PER_FRAME]
    if not used_frames:
        raise CalibrationError(f"no frame has at least {MIN_STARS_PER_FRAME} usable identified stars "
                               f"({int(keep.sum())} usable stars in {len(counts)} frames): nothing to calibrate")
    cams = [session.camera(c) for c in used_cams]
    sig = np.array([c.centroid_sigma_px or DEFAULT_CENTROID_SIGMA_PX for c in cams])
    brightness, kinds = _star_brightness(session, det, rows, cam_of, keep, used_cams)
    # blocks per (frame, camera) in sorted order, the stars of each in detection-index order
    fpos_of = np.full(len(frame_of), -1, dtype=np.int64)
    used_f = np.array(used_frames, dtype=np.int64)
    if used_f.size:
        order_f = np.argsort(used_f)
        pos = np.searchsorted(used_f[order_f], frame_of)
        pos = np.minimum(pos, len(used_f) - 1)
        hit = used_f[order_f][pos] == frame_of
        fpos_of[hit] = order_f[pos[hit]]
    cpos_of = np.full(len(cam_of), -1, dtype=np.int64)
    for i, c in enumerate(used_cams):
        cpos_of[cam_of == c] = i
    sel = np.flatnonzero(keep & (fpos_of >= 0) & (cpos_of >= 0))
    sel = sel[np.lexsort((sel, cpos_of[sel], fpos_of[sel]))]
    bf, bc = fpos_of[sel], cpos_of[sel]
    cuts = np.flatnonzero((np.diff(bf) != 0) | (np.diff(bc) != 0)) + 1
    x_all, y_all = np.asarray(det.x_px), np.asarray(det.y_px)
    blocks, block_rows = {}, {}
    for ks in np.split(sel, cuts) if sel.size else []:
        n, i = int(fpos_of[ks[0]]), int(cpos_of[ks[0]])
        r = rows[ks]
        blocks[(n, i)] = StarBlock(x_all[r].copy(), y_all[r].copy(), directions.s_enu[ks].copy(),
                                   np.full(len(ks), sig[i]), cams[i].pixel_size_um * 1e-3,
                                   brightness=brightness[ks].copy())
        block_rows[(n, i)] = r
    cpos = {c: i for i, c in enumerate(used_cams)}
    problem = gr.Problem(
        camera_ids=tuple(used_cams), reference=cpos[ref_id], frame_numbers=np.array(used_frames, dtype=np.int64),
        blocks=blocks, block_rows=block_rows,
        pixel_size_mm=np.array([c.pixel_size_um * 1e-3 for c in cams]),
        prior_p=np.array([c.intrinsics_prior.vector for c in cams]),
        prior_p_sigma=np.array([c.intrinsics_sigma for c in cams]),
        nominal_R_vf_cam=np.array([c.R_vf_cam_nominal for c in cams]),
        nominal_sigma_rad=np.radians([c.nominal_sigma_deg for c in cams]),
        sensor_px=np.array([[c.width_px, c.height_px] for c in cams], dtype=float),
        brightness_kind=tuple(kinds[c] for c in used_cams),
    )
    return problem, ex


def _star_brightness(session, det, rows, cam_of, keep, cam_ids):
    """Per identified detection (directions' order) its brightness (noise.py): the flux where every
    usable detection of its camera has one, else the catalog's 10^(−0.4 Hp); and the kind per camera."""
    cat = session.catalog()
    mag = cat.mag[cat.index_of(np.asarray(det.star_id)[rows].astype(str))] if len(rows) else np.zeros(0)
    out = noise.brightness_from_magnitude(mag)
    kinds = {}
    flux = np.asarray(det.flux, dtype=float)[rows] if det.flux is not None else np.full(len(rows), np.nan)
    for c in cam_ids:
        m = keep & (cam_of == c)
        if m.any() and np.all(np.isfinite(flux[m]) & (flux[m] > 0)):
            out[cam_of == c] = flux[cam_of == c]
            kinds[c] = "flux"
        else:
            kinds[c] = "catalog"
    return out, kinds


def preflight(problem: gr.Problem) -> None:
    """Every non-reference camera must share frames with the reference camera, and see stars that
    fix all three axes of its orientation (not a single direction)."""
    ref = problem.reference
    ref_frames = {n for (n, i) in problem.blocks if i == ref}
    for i, cid in enumerate(problem.camera_ids):
        mine = {n for (n, j) in problem.blocks if j == i}
        if not mine:
            raise CalibrationError(f"camera {cid} has identified stars only in frames with fewer than "
                                   f"{MIN_STARS_PER_FRAME} usable stars: nothing of it to calibrate")
        if i != ref and not (mine & ref_frames):
            raise CalibrationError(
                f"camera {cid} shares no frame with the reference camera {problem.camera_ids[ref]} "
                "(no synchronized identified stars): its orientation relative to VF is not observable")
        x = np.concatenate([problem.blocks[(n, i)].x_px for n in sorted(mine)])
        y = np.concatenate([problem.blocks[(n, i)].y_px for n in sorted(mine)])
        e = cm.raster_to_direction(x, y, cm.Intrinsics.from_vector(problem.prior_p[i], problem.pixel_size_mm[i]))
        if len(e) < 3:
            raise CalibrationError(f"camera {cid} has only {len(e)} identified stars; at least 3 are needed")
        sv = np.linalg.svd(e - e.mean(axis=0), compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-300):
            raise CalibrationError(f"camera {cid}: all its stars lie on one line in the image; the geometry "
                                   "does not determine its orientation")




# ============================================================================ results


@dataclass
class CameraResult:
    id: str
    R_vf_cam: np.ndarray
    intrinsics: np.ndarray  # [F, x0, y0, k1, k2]
    covariance: np.ndarray  # [rot (3), p (camera model dim)] square, scaled
    residual_rms_px: float
    residual_rms_before_px: float
    n_stars: int
    reference: bool
    pixel_size_mm: float
    width_px: int
    height_px: int
    noise_model: object = None  # noise.NoiseModel: the star noise sigma by brightness class
    estimated: bool = True  # False: its stars do not determine it (checks.py); its values are its prior
    rig: dict | None = None  # its change terms and clock offset (rig.py; calibrate._rig_result), or None

    @property
    def camera_model(self) -> cm.Intrinsics:
        return cm.Intrinsics.from_vector(self.intrinsics, self.pixel_size_mm)


@dataclass
class FamilyResult:
    """An extra factor family's part of the solution: its variables' values, their covariance (scaled
    by the variance factor) and its cross-covariance with the cameras' joint parameters (the order of
    ``Calibration.joint_parameters``), its residual count, χ² and noise scale."""

    name: str
    variables: list  # (name, value: 3×3 rotation or vector, component names)
    parameters: list  # "<family>.<variable>.<component>"
    covariance: np.ndarray
    cross_covariance: np.ndarray  # (len(parameters), len(joint_parameters))
    n_residuals: int
    chi2: float
    noise_scale: float
    own_noise: bool


@dataclass
class Calibration:
    session_name: str
    options: Options
    cameras: list  # CameraResult
    joint_parameters: list
    joint_covariance: np.ndarray
    frames: list  # (frame number, R_enu_vf, n_stars)
    sigma0: float
    variance_factor: float
    image_motion_sigma_arcsec: float | None
    n_observations: int
    outliers: list  # (frame, camera, star_id)
    exclusions: Exclusions
    eop: dict
    zenith_limit_deg: float
    iterations: int
    robust_threshold_px: float | None
    residual_rms_before_px: float
    residual_rms_after_px: float
    log: list
    seconds: float
    intrinsic_step_rms_px: dict | None = None  # sequential mode: per camera RMS after step 1
    values: gtsam.Values | None = None  # the solution, for factor families that add variables of their own
    families: list = field(default_factory=list)  # FamilyResult per extra factor family
    virtual_camera: dict | None = None  # the virtual camera's predicted accuracy (analysis.attitude_accuracy)
    imu: dict | None = None  # the IMU alignment (imu_calibration.imu_results), when the session has an IMU
    imu_residuals: list | None = None  # per gyro increment at the solution (imu_calibration.gyro_residuals)
    converged: bool = True  # every outer loop (both steps in the sequential mode) settled before its limit
    detections: object | None = None  # detections.DetectionTable: one record per identified detection
    rig: dict | None = None  # the rig model (rig.py): model, unit, reference, notes, covariate per frame and camera
    adequacy: dict | None = None  # the verdict and its tests (verdict.py; adequacy.Verdict.to_json)
    timings: dict = field(default_factory=dict)  # stage → wall seconds of this calibration


def _covariances(fit_: Fit, intr_cov: dict | None = None):
    """Per-camera blocks [rot (3), p (the camera model's)] and the joint matrix of all cameras'
    parameters (results order), and the layout columns in that order."""
    problem, opts = fit_.problem, fit_.options
    keys = gr.camera_keys(problem, opts)
    P = fit_.camera_covariance() * fit_.variance_factor
    D = cm.CAMERA_MODEL.dim
    slices, pos = {}, 0
    for i, kind, _ in keys:
        d = 3 if kind == "rot" else D if kind == "p" else int(problem.rig.free[i].sum())
        slices[(i, kind)] = slice(pos, pos + d)
        pos += d
    # the joint matrix in the order of the results: per camera [rot (non-ref)], then p
    order, full_names = [], []
    cid = problem.camera_ids
    for i in range(problem.n_cameras):
        if (i, "rot") in slices:
            order.extend(range(slices[(i, "rot")].start, slices[(i, "rot")].stop))
            full_names += [f"{cid[i]}.rot_x", f"{cid[i]}.rot_y", f"{cid[i]}.rot_z"]
        if (i, "p") in slices:
            order.extend(range(slices[(i, "p")].start, slices[(i, "p")].stop))
            full_names += [f"{cid[i]}.{n}" for n in cm.CAMERA_MODEL.names]
        if (i, "rig") in slices:
            order.extend(range(slices[(i, "rig")].start, slices[(i, "rig")].stop))
            comp = rg.component_names(problem.rig.unit)
            full_names += [f"{cid[i]}.{comp[j]}" for j in problem.rig.free_index(i)]
    order = np.array(order, dtype=int)
    P_joint = P[np.ix_(order, order)] if order.size else np.zeros((0, 0))
    per_cam, rig_cov = [], []
    for i in range(problem.n_cameras):
        B = np.zeros((3 + D, 3 + D))
        idx = []
        if (i, "rot") in slices:
            idx += [(list(range(3)), slices[(i, "rot")])]
        if (i, "p") in slices:
            idx += [(list(range(3, 3 + D)), slices[(i, "p")])]
        for a_dst, a_src in idx:
            for b_dst, b_src in idx:
                B[np.ix_(a_dst, b_dst)] = P[a_src, b_src]
        if intr_cov is not None and i in intr_cov:
            B[3:, 3:] = intr_cov[i]
        per_cam.append(B)
        rig_cov.append(P[slices[(i, "rig")], slices[(i, "rig")]] if (i, "rig") in slices else None)
    return per_cam, full_names, P_joint, order, rig_cov


def _family_results(f: Fit, order: np.ndarray) -> list:
    """FamilyResult of each extra family of the fit; ``order``: the cameras' layout columns in results order."""
    cam_keys = [k for _, _, k in gr.camera_keys(f.problem, f.options)]
    out = []
    for fam, terms in zip(f.families, f.family_terms):
        fvars = fam.variables(f.problem, f.options)
        if not fvars:
            continue
        P = f.joint_covariance(cam_keys + [v.key for v in fvars]) * f.variance_factor
        Mc = P.shape[0] - sum(v.dim for v in fvars)
        values = []
        for v in fvars:
            x = gr.value_of(f.values, v)
            values.append((v.name, x.matrix() if isinstance(x, gtsam.Rot3) else np.asarray(x, dtype=float),
                           v.components))
        out.append(FamilyResult(fam.name, values, [f"{fam.name}.{v.name}.{c}" for v in fvars for c in v.components],
                                P[Mc:, Mc:], P[Mc:, :Mc][:, order], terms.n_residuals, terms.chi2,
                                (f.family_scales or {}).get(fam.name, 1.0), bool(fam.own_noise)))
    return out


def calibrate(session, options: Options = Options(), say=None) -> Calibration:
    """Calibrate a session (see the module docstring); a singular system is a CalibrationError that
    names the frame or camera whose variable the stars do not determine."""
    problem_box: list = []
    if options.imu_mode not in ("joint", "two-stage"):
        raise ValueError(f"imu_mode: expected 'joint' or 'two-stage', got {options.imu_mode!r}")
    try:
        c = _calibrate(session, options, say, problem_box)
        if options.rig == "auto" and (c.rig is None or c.rig["model"] == "constant") and vd.found_a_change(c.adequacy):
            (say or (lambda m: None))("--rig auto: the adequacy tests find a change during the night and the session "
                                      "records no temperature: calibrating again with the drift model (--rig time)")
            problem_box.clear()
            c2 = _calibrate(session, dataclasses.replace(options, rig="time"), say, problem_box)
            c2.rig["notes"].insert(0, "--rig auto chose the drift model: with a constant rig the adequacy tests "
                                      "found a change during the night")
            c2.seconds += c.seconds
            c = c2
        if options.imu and session.imu is not None and options.imu_mode == "two-stage":
            (say or (lambda m: None))("IMU: R_vf_mf and the gyro bias from the calibrated frames (two-stage)")
            c.imu = imu_two_stage.two_stage(session, c, options.imu_weak_arcsec, say=say)
        return c
    except IndeterminateError as exc:
        if problem_box and exc.key is not None and options.mode == "joint":
            what = gr.describe_key(problem_box[0], exc.key, options.families)
        else:  # the sequential mode's first step numbers its variables per camera
            what = f"variable {gtsam.DefaultKeyFormatter(exc.key)}" if exc.key is not None else "a variable"
        imu_says = imu_plausibility.indeterminate_message(exc.key, what, bool(
            options.imu and session.imu is not None and options.imu_mode == "joint" and options.mode == "joint"))
        if imu_says:
            raise CalibrationError(imu_says) from None
        raise CalibrationError(
            f"{what} is not determined by the stars (the linear system is singular there): too few "
            "stars with weight left after the robust loss, or stars on one line; check that frame's "
            "or camera's identifications, or calibrate with the robust loss on") from None


def _calibrate(session, options: Options, say, problem_box: list) -> Calibration:
    say = say or (lambda m: None)
    t0 = time.perf_counter()
    if options.mode not in ("joint", "sequential"):
        raise ValueError(f"mode: expected 'joint' or 'sequential', got {options.mode!r}")
    say(f"astrometry ({options.model} model) for {int(session.detections.identified.sum()) if session.detections is not None else 0} identified detections")
    if not options.refraction:
        say("warning: refraction skipped (site not known precisely); the per-frame attitudes absorb the rest")
    timings: dict = {}
    mark = [t0]

    def lap(stage: str) -> None:  # the stages' wall time, for the summary's log and scripts/profile_end_to_end.py
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - mark[0]
        mark[0] = now

    directions = am.session_star_directions(session, options.model, options.zenith_limit_deg,
                                            refraction=options.refraction)
    lap("astrometry")
    problem, ex = build_problem(session, directions)
    problem_box.append(problem)
    checks.cameras_without_stars(ex.cameras_without_stars, options.allow_unestimated)  # exit 2, or marked
    ex.unidentified_note = checks.unidentified_note(session)
    for line in ex.lines():
        say(line)
    preflight(problem)
    problem = rg.with_model(session, problem, options.rig, options.time_offsets, say)
    problem_box[:] = [problem]
    say(f"graph: {checks.count(problem.n_frames, 'frame')}, {checks.count(problem.n_cameras, 'camera')}, "
        f"{checks.count(problem.n_stars(), 'star')}, {len(problem.blocks)} (frame, camera) factors")
    sigma_c = DEFAULT_IMAGE_MOTION_ARCSEC * ARCSEC_RAD if options.image_motion else None
    if sigma_c is not None and problem.n_cameras == 1:  # a lone camera's image motion is its frame's attitude
        sigma_c = None
        say("image motion: not estimable with one camera (it moves with the frame's attitude); not modelled")
    intr_cov, step1_rms, step1_converged = None, None, True
    if options.mode == "sequential" and not options.fix_intrinsics:
        fixed_p, intr_cov, step1_rms, step1_converged = _intrinsics_first(problem, options, say)
        gopt = gr.GraphOptions(False, sigma_c, fixed_p)
        warnings.warn(CalibrationWarning(
            "sequential mode: the orientations' covariance is conditional on the first step's intrinsics, so it "
            "is over-confident (actual/predicted 1.7–2.1 over 20 simulated sessions, README); use --mode joint "
            "for an error budget"), stacklevel=2)
    elif options.fix_intrinsics:
        gopt = gr.GraphOptions(False, sigma_c, problem.prior_p.copy())
    else:
        gopt = gr.GraphOptions(True, sigma_c, None)
    families = tuple(options.families) + imu_calibration.imu_families(session, options, say)
    lap("problem, preflight, rig, sequential step 1")
    problem, f, ex.frames_all_rejected = checks.fit_leaving_out_frames(
        problem, gopt, say, robust=options.robust, robust_px=options.robust_px, families=families,
        max_outer=options.max_outer, noise_model=options.noise_model)
    problem_box[:] = [problem]
    if not options.robust:
        checks.warn_gross_outliers_in_least_squares(f, problem, session.detections)
    elif options.robust_px is not None:
        checks.warn_gross_outliers_in_least_squares(f, problem, session.detections,
                                              f"the robust threshold --robust {options.robust_px:g} px",
                                              "leave --robust to its default (4 × the robust residual sigma)")
    if not options.fix_intrinsics:  # estimated here, or in the sequential mode's first step
        for i, cid in enumerate(problem.camera_ids):
            cam = session.camera(cid)
            p_i = f.values.atVector(gr.K(i)) if f.options.free_intrinsics else f.options.fixed_p[i]
            bad = cm.sensor_problem(cm.Intrinsics.from_vector(p_i, problem.pixel_size_mm[i]), cam.width_px,
                                    cam.height_px)
            if bad:
                raise CalibrationError(f"camera {cid}: the estimated intrinsics are not physical — {bad}; check its "
                                       "pixel_size_um and focal_length_mm in session.toml and its identifications")
    lap("fit (outer rounds, solves, covariance)")
    per_cam_cov, names, P_joint, order, rig_cov = _covariances(f, intr_cov)
    estimated = checks.estimated_cameras(problem, f.weights, f.options.free_intrinsics,
                                         options.allow_unestimated)
    stars_per_cam = np.zeros(problem.n_cameras, dtype=np.int64)
    stars_per_frame = np.zeros(problem.n_frames, dtype=np.int64)
    for (n, i), b in problem.blocks.items():
        stars_per_cam[i] += len(b)
        stars_per_frame[n] += len(b)
    cams = []
    for i, cid in enumerate(problem.camera_ids):
        R = np.eye(3) if i == problem.reference else f.values.atRot3(gr.C(i)).matrix()
        p = f.values.atVector(gr.K(i)) if f.options.free_intrinsics else f.options.fixed_p[i]
        n_i = int(stars_per_cam[i])
        cam = session.camera(cid)
        cams.append(CameraResult(cid, R, np.array(p), per_cam_cov[i], _rms_px(f.residuals_after, f.weights, i),
                                 _rms_px(f.residuals_before, f.weights, i), n_i, i == problem.reference,
                                 problem.pixel_size_mm[i], cam.width_px, cam.height_px,
                                 noise_model=noise_model(f, i) if estimated[i] else None, estimated=estimated[i],
                                 rig=rg.camera_result(problem, f.values, i, rig_cov[i])))
    for message in checks.prior_conflicts(problem, [c.R_vf_cam for c in cams], [c.intrinsics for c in cams],
                                          estimated, free_intrinsics=not options.fix_intrinsics):
        warnings.warn(CalibrationWarning(message), stacklevel=3)
    cams = checks.with_starless_cameras(session, cams, ex.cameras_without_stars,
                                        lambda cam: CameraResult(cam.id, cam.R_vf_cam_nominal, np.array(
                                            cam.intrinsics_prior.vector), checks.prior_covariance(cam), float("nan"),
                                            float("nan"), 0, False, cam.pixel_size_um * 1e-3, cam.width_px,
                                            cam.height_px, estimated=False))
    frames = [(int(problem.frame_numbers[n]), f.values.atRot3(gr.A(n)).matrix(),
               int(stars_per_frame[n])) for n in range(problem.n_frames)]
    outliers = []
    det = session.detections
    if f.robust_threshold_px is not None:
        for key, b in problem.blocks.items():
            for r in problem.block_rows[key][f.weights[key] < 1.0]:
                outliers.append((int(det.frame[r]), str(det.camera[r]), str(det.star_id[r])))
    outliers.sort()
    lap("results: covariances, checks")
    detections = detection_table(session, directions, problem, f)  # the record: residuals.csv and later stages
    lap("detection record")
    fam_results = _family_results(f, order)
    imu_section, imu_rows = imu_calibration.imu_outputs(session, options, families, fam_results, problem, f,
                                                          frames, P_joint)
    lap("families, IMU results")
    adequacy = vd.verdict_json(session, problem, f, detections, say) if options.adequacy else None
    lap("verdict (adequacy tests, halves, positions)")
    return Calibration(
        session_name=session.name, options=options, cameras=cams, joint_parameters=names, joint_covariance=P_joint,
        frames=frames, sigma0=float(f.scale * np.sqrt(f.variance_factor)), variance_factor=f.variance_factor,
        image_motion_sigma_arcsec=None if f.sigma_c_rad is None else f.sigma_c_rad / ARCSEC_RAD,
        n_observations=problem.n_stars(), outliers=outliers, exclusions=ex,
        eop={**directions.eop.summary()}, zenith_limit_deg=directions.zenith_limit_deg, iterations=f.iterations, robust_threshold_px=f.robust_threshold_px,
        residual_rms_before_px=_rms_px(f.residuals_before, f.weights),
        residual_rms_after_px=_rms_px(f.residuals_after, f.weights),
        log=f.log, seconds=time.perf_counter() - t0, intrinsic_step_rms_px=step1_rms, values=f.values,
        families=fam_results, imu=imu_section, imu_residuals=imu_rows,
        converged=f.converged and step1_converged, detections=detections, rig=rg.summary(problem),
        adequacy=adequacy, timings=timings,
    )


def _intrinsics_first(problem: gr.Problem, options: Options, say):
    """Sequential mode, step 1: each camera alone (I = 1): its intrinsics and its own per-frame attitudes."""
    fixed_p = problem.prior_p.copy()
    covs, rms, converged = {}, {}, True
    for i, cid in enumerate(problem.camera_ids):
        frames_i = sorted(n for (n, j), b in problem.blocks.items() if j == i and len(b) >= MIN_STARS_PER_FRAME)
        if not frames_i:
            say(f"sequential: camera {cid} has no frame with {MIN_STARS_PER_FRAME} stars; factory intrinsics kept")
            continue
        sub = gr.Problem(
            camera_ids=(cid,), reference=0, frame_numbers=problem.frame_numbers[frames_i],
            blocks={(k, 0): problem.blocks[(n, i)] for k, n in enumerate(frames_i)},
            block_rows={(k, 0): problem.block_rows[(n, i)] for k, n in enumerate(frames_i)},
            pixel_size_mm=problem.pixel_size_mm[i:i + 1], prior_p=problem.prior_p[i:i + 1],
            prior_p_sigma=problem.prior_p_sigma[i:i + 1], nominal_R_vf_cam=np.eye(3)[None],
            nominal_sigma_rad=problem.nominal_sigma_rad[i:i + 1], sensor_px=problem.sensor_px[i:i + 1])
        # image motion of a lone camera is its frame attitude: no separate variable in this step
        f = fit(sub, gr.GraphOptions(True, None, None), robust=options.robust, robust_px=options.robust_px,
                max_outer=options.max_outer, label=f"sequential step 1, camera {cid}",
                noise_model=options.noise_model)
        converged = converged and f.converged
        fixed_p[i] = f.values.atVector(gr.K(0))
        covs[i] = f.camera_covariance() * f.variance_factor  # sub-problem: the only camera key is K(0)
        rms[cid] = _rms_px(f.residuals_after, f.weights)
        say(f"sequential: {cid} intrinsics from {len(frames_i)} frames, residual RMS {rms[cid]:.4f} px")
    return fixed_p, covs, rms, converged


ypr_sigma_arcsec = rotations.ypr_sigma_arcsec  # where it was; the formula lives with the rotations
