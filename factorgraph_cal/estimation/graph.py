"""The calibration graph: the one place that knows the key scheme.

Variables (method.md §5):

* ``A(n)`` — ``Rot3`` ``R_enu_vf`` of used frame n (VF → ENU);
* ``C(i)`` — ``Rot3`` ``R_vf_cam`` of non-reference camera i (CF_i → VF);
  the reference camera's is the identity, a constant;
* ``K(i)`` — ``Vector5`` intrinsics ``[F_mm, x0_px, y0_px, k1, k2]`` of camera i
  (absent when the intrinsics are held);
* ``T(n·I + i)`` — ``Vector2`` image-motion tilt (rad) of (frame n, camera i),
  with a zero-mean prior of sigma σ_c (the correlated image motion of method.md §5).

The graph is composed of *factor families* (:class:`FactorFamily`): stars,
intrinsics priors, orientation priors, image-motion priors.  A later step (the
IMU alignment) adds its own family — its own variables (:class:`FamilyVariable`,
keys from the registry :data:`KEY_KINDS`) and factors — to the same graph
without touching these; both solvers and the bookkeeping (parameter count, χ²,
redundancy, covariance, results) take it in (estimation/families.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.estimation.factors import StarFactorKeys, star_factor

A = gtsam.symbol_shorthand.A  # frame attitude R_enu_vf
C = gtsam.symbol_shorthand.C  # camera orientation R_vf_cam
K = gtsam.symbol_shorthand.K  # camera intrinsics
T = gtsam.symbol_shorthand.T  # image motion of a (frame, camera)
H = gtsam.symbol_shorthand.H  # a camera's rig-change terms and clock offset (rig.py), its free components


@dataclass(frozen=True)
class KeyKind:
    """One letter of the key scheme: what its variables are, their dimension and who owns them."""

    letter: str
    meaning: str
    dim: int | None  # None: per owner (e.g. a family's vectors)
    owner: str


KEY_KINDS: dict[str, KeyKind] = {}


def register_key(letter: str, meaning: str, dim: int | None, owner: str) -> KeyKind:
    """Claim a key letter; a letter claimed by another owner is an error (two families, one letter)."""
    kind = KeyKind(letter, meaning, dim, owner)
    held = KEY_KINDS.get(letter)
    if held is not None and held != kind:
        raise ValueError(f"key letter {letter!r} is taken by {held.owner} ({held.meaning}); {owner} must pick another")
    KEY_KINDS[letter] = kind
    return kind


for _letter, _meaning, _dim in (("a", "frame attitude R_enu_vf", 3), ("c", "camera orientation R_vf_cam", 3),
                                ("k", "camera intrinsics", cm.CAMERA_MODEL.dim),
                                ("t", "image-motion tilt of a (frame, camera)", 2),
                                ("h", "a camera's change with temperature or time and its clock offset (rig.py)",
                                 None)):
    register_key(_letter, _meaning, _dim, "stars")


def key_letter(key: int) -> str:
    return chr(gtsam.Symbol(key).chr())


def tilt_key(problem: "Problem", n: int, i: int) -> int:
    """The image-motion key of (used frame n, camera i): ``T(n·I + i)``."""
    return T(n * problem.n_cameras + i)


def tilt_block(problem: "Problem", key: int) -> tuple[int, int]:
    """(n, i) of an image-motion key (the inverse of tilt_key)."""
    j = int(gtsam.Symbol(key).index())
    return j // problem.n_cameras, j % problem.n_cameras

_MIN_PRIOR_SIGMA = 1e-9  # a zero sigma in session.toml holds the value; GTSAM needs a finite one


@dataclass(eq=False)
class Problem:
    """What the graph is built from: per (frame, camera) star blocks and the cameras' priors."""

    camera_ids: tuple[str, ...]
    reference: int  # index of the reference camera
    frame_numbers: np.ndarray  # session frame numbers of the used frames, in graph order
    blocks: dict  # (n, i) → StarBlock
    block_rows: dict  # (n, i) → detection rows of the block's stars
    pixel_size_mm: np.ndarray  # per camera
    prior_p: np.ndarray  # (I, 5) factory intrinsics
    prior_p_sigma: np.ndarray  # (I, 5)
    nominal_R_vf_cam: np.ndarray  # (I, 3, 3)
    nominal_sigma_rad: np.ndarray  # (I,)
    sensor_px: np.ndarray  # (I, 2) width, height
    brightness_kind: tuple = ()  # per camera: "flux" or "catalog" (what StarBlock.brightness is; noise.py)
    rig: object = None  # rig.RigModel: a changing rig and clock offsets in the star equation (None: constant)

    @property
    def has_rig(self) -> bool:
        return self.rig is not None and self.rig.active

    @property
    def n_frames(self) -> int:
        return len(self.frame_numbers)

    @property
    def n_cameras(self) -> int:
        return len(self.camera_ids)

    def n_stars(self) -> int:
        return sum(len(b) for b in self.blocks.values())


@dataclass
class GraphOptions:
    free_intrinsics: bool = True
    image_motion_sigma_rad: float | None = None  # None: no image-motion variables
    fixed_p: np.ndarray | None = None  # (I, 5) held intrinsics when not free


@dataclass(frozen=True)
class FamilyVariable:
    """A variable of an extra factor family: its key (a letter claimed with register_key), its name in
    the results, the initial value (``gtsam.Rot3`` or a vector), and the effect of a unit tangent
    correction on a direction (rad per unit, per component) for the convergence test."""

    key: int
    name: str
    initial: object
    scale_rad: tuple
    components: tuple  # component names in the results, e.g. ("rot_x", "rot_y", "rot_z")

    @property
    def dim(self) -> int:
        return len(self.components)


class FactorFamily:
    """A set of variables and factors added to the graph by one concept.

    The default families (below) are the stars and the priors.  An extra family (estimation/families.py)
    declares ``variables`` and ``factors`` — GTSAM factors on its variables, on frame attitudes ``A(n)``
    and on the camera keys — which both solvers use: the reference path adds them to its graph, the fast
    path linearizes them with GTSAM into its reduced system.  ``own_noise``: the family's noise has its
    own variance component (its factors' sigmas × a scale the outer loop estimates)."""

    name = "family"
    own_noise = False
    robust = False  # True if a factor has a robust noise model (its error is then not ½|whitened residual|²)

    def variables(self, problem: Problem, options: GraphOptions) -> list[FamilyVariable]:
        return []

    def factors(self, problem: Problem, options: GraphOptions, sigma_scale: float = 1.0) -> gtsam.NonlinearFactorGraph:
        return gtsam.NonlinearFactorGraph()

    def add(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, problem: Problem,
            options: GraphOptions, sigma_scale: float = 1.0) -> None:
        """The family's factors into ``graph``; its variables' initial values into ``values`` where absent."""
        if values is not None:
            for v in self.variables(problem, options):
                if not values.exists(v.key):
                    insert_value(values, v.key, v.initial)
        graph.push_back(self.factors(problem, options, sigma_scale))


def insert_value(values: gtsam.Values, key: int, value) -> None:
    """Insert a ``gtsam.Rot3`` or a vector (as float64) under ``key``."""
    if isinstance(value, gtsam.Rot3):
        values.insert(key, value)
    else:
        values.insert(key, np.asarray(value, dtype=float))


def value_of(values: gtsam.Values, var: FamilyVariable):
    """A family variable's value in ``values``, of its initial value's type."""
    return values.atRot3(var.key) if isinstance(var.initial, gtsam.Rot3) else values.atVector(var.key)


class StarFamily(FactorFamily):
    name = "stars"

    def add(self, graph, values, problem, options, sigma_scale=1.0):
        for (n, i), block in problem.blocks.items():
            keys = StarFactorKeys(
                frame=A(n),
                camera=None if i == problem.reference else C(i),
                intrinsics=K(i) if options.free_intrinsics else None,
                image_motion=tilt_key(problem, n, i) if options.image_motion_sigma_rad is not None else None,
                fixed_p=None if options.free_intrinsics else options.fixed_p[i],
            )
            graph.add(star_factor(block, keys))


class IntrinsicsPriorFamily(FactorFamily):
    name = "intrinsics priors"

    def add(self, graph, values, problem, options, sigma_scale=1.0):
        if not options.free_intrinsics:
            return
        for i in range(problem.n_cameras):
            sig = np.maximum(problem.prior_p_sigma[i], _MIN_PRIOR_SIGMA)
            graph.add(gtsam.PriorFactorVector(K(i), problem.prior_p[i], gtsam.noiseModel.Diagonal.Sigmas(sig)))


class OrientationPriorFamily(FactorFamily):
    name = "orientation priors"

    def add(self, graph, values, problem, options, sigma_scale=1.0):
        for i in range(problem.n_cameras):
            if i == problem.reference:
                continue
            graph.add(gtsam.PriorFactorRot3(C(i), gtsam.Rot3(problem.nominal_R_vf_cam[i]),
                                            gtsam.noiseModel.Isotropic.Sigma(3, problem.nominal_sigma_rad[i])))


class RigPriorFamily(FactorFamily):
    """The weak priors of the rig's change terms and the clock offsets' priors (rig.py)."""

    name = "rig priors"

    def add(self, graph, values, problem, options, sigma_scale=1.0):
        if not problem.has_rig:
            return
        rig = problem.rig
        for i in range(problem.n_cameras):
            f = rig.free[i]
            if f.any():
                sig = np.maximum(rig.prior_sigma[i, f], _MIN_PRIOR_SIGMA)
                graph.add(gtsam.PriorFactorVector(H(i), rig.prior[i, f].astype(float),
                                                  gtsam.noiseModel.Diagonal.Sigmas(sig)))


class ImageMotionFamily(FactorFamily):
    name = "image motion"

    def add(self, graph, values, problem, options, sigma_scale=1.0):
        if options.image_motion_sigma_rad is None:
            return
        noise = gtsam.noiseModel.Isotropic.Sigma(2, options.image_motion_sigma_rad)
        for (n, i) in problem.blocks:
            graph.add(gtsam.PriorFactorVector(tilt_key(problem, n, i), np.zeros(2), noise))


DEFAULT_FAMILIES = (StarFamily(), IntrinsicsPriorFamily(), OrientationPriorFamily(), ImageMotionFamily())


def build_graph(problem: Problem, options: GraphOptions, values: gtsam.Values,
                families=DEFAULT_FAMILIES, scales: dict | None = None) -> gtsam.NonlinearFactorGraph:
    """Compose the graph from ``families`` (``scales``: family name → noise scale of a family with its
    own variance component); a family may insert initial values of its own variables."""
    graph = gtsam.NonlinearFactorGraph()
    for fam in families:
        fam.add(graph, values, problem, options, (scales or {}).get(fam.name, 1.0))
    return graph


# ----------------------------------------------------------------------------- initial values


def initial_values(problem: Problem, options: GraphOptions, init_p=None, init_R_vf_cam=None) -> gtsam.Values:
    """Per-frame Wahba (method.md §5) with the reference camera when it sees ≥ 3 stars (an *anchored*
    frame); each camera's orientation by Wahba over its stars in the anchored frames (all its frames
    when it has fewer than 3 there: frames set through its nominal orientation would only return it);
    then every frame not anchored, or whose few (< 6) reference stars fit fewer of the frame's stars than
    the pooled stars of all cameras do (e.g. 3 reference stars, one misidentified), from all cameras
    through those orientations. All with gross outliers gated out (rotations.solve_wahba_robust)."""
    I = problem.n_cameras
    p = problem.prior_p if init_p is None else init_p
    R_cam = problem.nominal_R_vf_cam.copy() if init_R_vf_cam is None else init_R_vf_cam.copy()
    R_cam[problem.reference] = np.eye(3)
    dirs = _block_directions(problem, p)
    anchor = [n for n in range(problem.n_frames)
              if (n, problem.reference) in problem.blocks and len(problem.blocks[(n, problem.reference)]) >= 3]
    R_frame = {}
    if anchor:  # R_enu_vf of each anchored frame, all frames' robust Wahba at once
        e_vf = [dirs[(n, problem.reference)] for n in anchor]
        R_all = rotations.solve_wahba_robust_groups(
            np.concatenate(e_vf), np.concatenate([problem.blocks[(n, problem.reference)].s_enu for n in anchor]),
            np.cumsum([0] + [len(e) for e in e_vf[:-1]]))
        R_frame = dict(zip(anchor, R_all))
    anchored, oriented = set(R_frame), {problem.reference}
    for i in range(I):
        frames_i = [n for n in range(problem.n_frames) if (n, i) in dirs and n in anchored]
        if i != problem.reference and sum(len(dirs[(n, i)]) for n in frames_i) >= 3:
            R_cam[i] = _camera_orientation(problem, dirs, R_frame, i, frames_i)
            oriented.add(i)
    for n in range(problem.n_frames):
        if n not in anchored or _fits_fewer_than_pooled(problem, dirs, R_frame[n], R_cam, n):
            R_frame[n] = _pooled_attitude(problem, dirs, R_cam, n)
    for i in set(range(I)) - oriented:  # too few stars in anchored frames: over all its frames' attitudes
        frames_i = [n for n in range(problem.n_frames) if (n, i) in dirs]
        if sum(len(dirs[(n, i)]) for n in frames_i) >= 2:
            R_cam[i] = _camera_orientation(problem, dirs, R_frame, i, frames_i)
    values = gtsam.Values()
    for n in range(problem.n_frames):
        values.insert(A(n), gtsam.Rot3(R_frame[n]))
    for i in range(I):
        if i != problem.reference:
            values.insert(C(i), gtsam.Rot3(R_cam[i]))
        if options.free_intrinsics:
            values.insert(K(i), np.asarray(p[i], dtype=float))
        if problem.has_rig and problem.rig.free[i].any():
            values.insert(H(i), problem.rig.initial(i))
    if options.image_motion_sigma_rad is not None:
        for (n, i) in problem.blocks:
            values.insert(tilt_key(problem, n, i), np.zeros(2))
    return values


INIT_INLIER_GATE_RAD = 2e-3  # 7′: far above a start's error (arc-seconds to a few arc-minutes), far below a wrong id's
INIT_FEW_REFERENCE_STARS = 6  # below this the reference camera's own attitude is checked against all cameras'


def _camera_orientation(problem: Problem, dirs: dict, R_frame: dict, i: int, frames: list) -> np.ndarray:
    """R_vf_cam of camera i by robust Wahba over its stars in ``frames`` (their attitudes R_frame)."""
    e_cam = np.concatenate([dirs[(n, i)] for n in frames])
    v_vf = np.concatenate([problem.blocks[(n, i)].s_enu @ R_frame[n] for n in frames])
    return rotations.solve_wahba_robust(e_cam, v_vf)[0]


def _pooled_attitude(problem: Problem, dirs: dict, R_cam: np.ndarray, n: int) -> np.ndarray:
    """R_enu_vf of frame n by robust Wahba over the stars of all its cameras, through R_cam."""
    parts = [(dirs[(n, i)] @ R_cam[i].T, problem.blocks[(n, i)].s_enu)
             for i in range(problem.n_cameras) if (n, i) in dirs]
    return rotations.solve_wahba_robust(np.concatenate([a for a, _ in parts]),
                                        np.concatenate([b for _, b in parts]))[0]


def _inliers(problem: Problem, dirs: dict, R_enu_vf: np.ndarray, R_cam: np.ndarray, n: int) -> int:
    """How many of frame n's stars (all cameras, through R_cam) lie within INIT_INLIER_GATE_RAD at R_enu_vf."""
    count = 0
    for i in range(problem.n_cameras):
        if (n, i) in dirs:
            cos = np.sum((dirs[(n, i)] @ R_cam[i].T) * (problem.blocks[(n, i)].s_enu @ R_enu_vf), axis=1)
            count += int(np.sum(cos >= np.cos(INIT_INLIER_GATE_RAD)))
    return count


def _fits_fewer_than_pooled(problem: Problem, dirs: dict, R_ref: np.ndarray, R_cam: np.ndarray, n: int) -> bool:
    """True when the reference camera sees fewer than INIT_FEW_REFERENCE_STARS stars in frame n (too few
    for the robust Wahba to outvote a wrong id), its other cameras ≥ 3, fewer than half of the frame's
    stars fit the reference camera's attitude R_ref, and the pooled attitude of all cameras fits more."""
    n_ref = len(dirs[(n, problem.reference)])
    n_other = sum(len(dirs[(n, i)]) for i in range(problem.n_cameras) if i != problem.reference and (n, i) in dirs)
    if (n_ref >= INIT_FEW_REFERENCE_STARS or n_other < 3
            or 2 * _inliers(problem, dirs, R_ref, R_cam, n) >= n_ref + n_other):
        return False
    return _inliers(problem, dirs, _pooled_attitude(problem, dirs, R_cam, n), R_cam, n) > _inliers(
        problem, dirs, R_ref, R_cam, n)


def _block_directions(problem: Problem, p) -> dict:
    """Raster → CF unit direction of every star with intrinsics ``p`` (one vectorized call per camera)."""
    out = {}
    for i in range(problem.n_cameras):
        keys = [key for key in problem.blocks if key[1] == i]
        if not keys:
            continue
        x = np.concatenate([problem.blocks[k].x_px for k in keys])
        y = np.concatenate([problem.blocks[k].y_px for k in keys])
        e = cm.raster_to_direction(x, y, cm.Intrinsics.from_vector(p[i], problem.pixel_size_mm[i]))
        sizes = np.cumsum([len(problem.blocks[k]) for k in keys])[:-1]
        out.update(zip(keys, np.split(e, sizes)))
    return out


def camera_keys(problem: Problem, options: GraphOptions) -> list[tuple[int, str, int]]:
    """The camera parameter keys in results order: ``(camera index, kind, key)`` with kind 'rot' or 'p'."""
    out = []
    for i in range(problem.n_cameras):
        if i != problem.reference:
            out.append((i, "rot", C(i)))
        if options.free_intrinsics:
            out.append((i, "p", K(i)))
        if problem.has_rig and problem.rig.free[i].any():
            out.append((i, "rig", H(i)))
    return out


def key_scale_rad(problem: Problem, key: int, dim: int, family_scales: dict | None = None) -> np.ndarray:
    """Converts a tangent correction of ``key`` into its effect on a direction (rad), for convergence tests:
    the camera model's for intrinsics, a family variable's declared scale (``family_scales``: key →
    scale), 1 for rotations and tilts (already rad)."""
    if family_scales and key in family_scales:
        return np.asarray(family_scales[key], dtype=float)
    sym = gtsam.Symbol(key)
    if chr(sym.chr()) == "h":
        i = sym.index()
        rho = 0.5 * np.hypot(*problem.sensor_px[i]) * problem.pixel_size_mm[i] / problem.prior_p[i][0]
        return problem.rig.convergence_scale(i, rho)
    if chr(sym.chr()) != "k":
        return np.ones(dim)
    i = sym.index()
    return cm.CAMERA_MODEL.convergence_scale(problem.prior_p[i], problem.pixel_size_mm[i], problem.sensor_px[i])


def describe_key(problem: Problem, key: int, families=()) -> str:
    """What a graph key stands for, in the session's terms (frame numbers, camera ids, family variables)."""
    s = gtsam.Symbol(key)
    kind, j = chr(s.chr()), int(s.index())
    cid, I = problem.camera_ids, problem.n_cameras
    for fam in families:
        for v in fam.variables(problem, GraphOptions()):
            if v.key == key:
                return f"the variable {v.name} of the {fam.name} family"
    if kind == "a" and j < problem.n_frames:
        return f"the attitude of frame {int(problem.frame_numbers[j])}"
    if kind == "c" and j < I:
        return f"the orientation of camera {cid[j]}"
    if kind == "k" and j < I:
        return f"the intrinsics of camera {cid[j]}"
    if kind == "h" and j < I:
        return f"the change with temperature or time, or the clock offset, of camera {cid[j]}"
    if kind == "t" and tilt_block(problem, key)[0] < problem.n_frames:
        n, i = tilt_block(problem, key)
        return f"the image motion of frame {int(problem.frame_numbers[n])}, camera {cid[i]}"
    return f"variable {gtsam.DefaultKeyFormatter(key)}"
