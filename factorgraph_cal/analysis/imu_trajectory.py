"""The IMU's trajectory from the gyros alone (method.md §10): static *positions*, the *turns* between
them, and whether the turns make ``R_vf_mf`` observable.

A sample k holds the mean inertial rate ω_k of MF over ``(t_{k−1}, t_k]`` (session-format.md).

* **Positions**: the rate averaged over a centred window of ``window_s`` (the angle increment over the
  window / its length) below ``static_rate_rad_s`` — well above the Earth rate (15.04 °/h = 0.0042 °/s),
  the static floor — for at least ``min_position_s``.
* **Turns**: everything between two consecutive positions, trimmed at both ends of the samples whose
  rate differs from the neighbouring position's mean rate by less than the threshold (the window widens
  the moving stretch by up to ``window_s / 2`` on each side). The turn is the product of the increments,
  ``ΔR_mf = Π_k Exp(ω_k Δt_k)`` (right-multiplied: MF at the start → MF at the end), as a quaternion
  reduced pairwise; its angle (≤ 180°) and axis are in MF. With a constant rate ω over the turn the
  product is exactly ``Exp(ω T)``.
* **Observability** (A X = X B): an increment about axis a leaves X's error along a unseen, and gives
  information ``4 sin²(θ/2) (I − a aᵀ)``. Turns of ≥ ``min_turn_deg`` about two axes at least
  ``min_axis_separation_deg`` apart make all three components observable; about one axis only, the
  component along it is poorly observable (the Earth rate alone); without turns, none is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorgraph_cal.geometry import rotations

EARTH_RATE_RAD_S = 7.2921150e-5  # sidereal rotation rate of the Earth, 15.04 °/h
STATIC_RATE_RAD_S = np.radians(0.1)  # 0.1 °/s ≈ 24 × the Earth rate
WINDOW_S = 1.0
MIN_POSITION_S = 5.0
MIN_TURN_DEG = 1.0
MIN_AXIS_SEPARATION_DEG = 10.0
NOISE_FACTOR = 10.0  # the threshold is also at least this × the window-averaged rate noise (|ω|, 3 axes)


@dataclass(frozen=True, eq=False)
class Position:
    """A static stretch: intervals ``first … last`` (interval k is ``(t_{k−1}, t_k]``, k ≥ 1)."""

    first: int
    last: int
    start_s: float  # t_s[first − 1]
    end_s: float  # t_s[last]
    omega_mf_rad_s: np.ndarray  # mean rate: the Earth rate in MF + the gyro bias
    f_mf_m_s2: np.ndarray | None  # mean specific force in MF (≈ 9.8 m/s² up)

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True, eq=False)
class Turn:
    """The rotation between two positions, intervals ``first … last``."""

    first: int
    last: int
    start_s: float
    end_s: float
    R_mf0_mf1: np.ndarray  # MF at the end → MF at the start: Π Exp(ω_k Δt_k)
    angle_rad: float  # ≤ π
    axis_mf: np.ndarray  # unit; in MF (the same at the start and at the end)
    peak_rate_rad_s: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True, eq=False)
class Observability:
    """What the turns say about ``R_vf_mf`` (module docstring)."""

    verdict: str  # "observable" | "one axis" | "no turn"
    n_turns: int  # turns of at least min_turn_deg
    separation_deg: float  # largest angle between two turn axes (as lines: 0 … 90°)
    weak_axis_mf: np.ndarray | None  # the least observable direction of X's error, in MF
    relative_strength: float  # √(λ_min / λ_max) of Σ 4 sin²(θ/2)(I − a aᵀ); 0 when not observable

    @property
    def observable(self) -> bool:
        return self.verdict == "observable"

    def describe(self) -> str:
        if self.verdict == "no turn":
            return "not observable from turns: the gyros see no turn (between positions only the Earth rate, weak)"
        axis = _vec(self.weak_axis_mf)
        if self.verdict == "one axis":
            return (f"poorly observable: {self.n_turns} turn(s) about one axis only; the rotation about {axis} "
                    "(MF) is left to the Earth rate")
        return (f"observable: {self.n_turns} turns about axes up to {self.separation_deg:.1f}° apart; weakest "
                f"direction {axis} (MF) at {self.relative_strength:.2f} of the strongest")


@dataclass(frozen=True, eq=False)
class Trajectory:
    positions: tuple[Position, ...]
    turns: tuple[Turn, ...]
    moving_before_s: float  # motion before the first position (not a turn)
    moving_after_s: float  # after the last
    static_rate_rad_s: float  # the threshold used
    observability: Observability


def _vec(v) -> str:
    return "(" + ", ".join(f"{x + 0.0:+.4f}" for x in v) + ")"


def static_threshold_rad_s(noise_rad_s_sqrt_hz: float | None = None, window_s: float = WINDOW_S) -> float:
    """``max(STATIC_RATE_RAD_S, NOISE_FACTOR · √3 · N / √window_s)``."""
    floor = 0.0 if noise_rad_s_sqrt_hz is None else NOISE_FACTOR * np.sqrt(3.0 / window_s) * noise_rad_s_sqrt_hz
    return max(STATIC_RATE_RAD_S, floor)


def window_mean_rate(t_s, omega_mf_rad_s, window_s: float = WINDOW_S) -> np.ndarray:
    """Per interval k ≥ 1 (row k − 1): the mean rate over the samples spanning ``window_s`` around its
    centre, ``(A(t_hi) − A(t_lo)) / (t_hi − t_lo)`` with A the integrated angle increments."""
    t = np.asarray(t_s, dtype=float)
    dt = np.diff(t)
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(omega_mf_rad_s[1:] * dt[:, None], axis=0)])
    centre = 0.5 * (t[1:] + t[:-1])
    j = np.arange(len(dt))
    lo = np.minimum(np.maximum(np.searchsorted(t, centre - window_s / 2, "right") - 1, 0), j)
    hi = np.maximum(np.minimum(np.searchsorted(t, centre + window_s / 2, "left"), len(t) - 1), j + 1)
    return (cum[hi] - cum[lo]) / (t[hi] - t[lo])[:, None]


def integrate(omega_mf_rad_s, dt_s) -> np.ndarray:
    """``Π_k Exp(ω_k Δt_k)`` in order, as a unit quaternion [w, x, y, z] (pairwise products: log₂ n steps)."""
    phi = np.asarray(omega_mf_rad_s, dtype=float) * np.asarray(dt_s, dtype=float)[:, None]
    half = 0.5 * np.linalg.norm(phi, axis=1)
    sinc = np.where(half > 1e-8, np.sin(half) / np.where(half > 1e-8, half, 1.0), 1.0 - half**2 / 6.0)
    q = np.concatenate([np.cos(half)[:, None], 0.5 * sinc[:, None] * phi], axis=1)
    if not len(q):
        return np.array([1.0, 0.0, 0.0, 0.0])
    while len(q) > 1:
        if len(q) % 2:
            q = np.vstack([q, [1.0, 0.0, 0.0, 0.0]])
        q = _qmul(q[0::2], q[1::2])
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[0] if q[0, 0] >= 0 else -q[0]


def _qmul(a, b):
    """Hamilton products of quaternion rows."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist()))


def analyze(t_s, omega_mf_rad_s, f_mf_m_s2=None, *, static_rate_rad_s: float | None = None,
            window_s: float = WINDOW_S, min_position_s: float = MIN_POSITION_S, min_turn_deg: float = MIN_TURN_DEG,
            min_axis_separation_deg: float = MIN_AXIS_SEPARATION_DEG) -> Trajectory:
    """Positions, turns and the observability verdict of one IMU record (module docstring)."""
    t = np.asarray(t_s, dtype=float)
    w_all = np.asarray(omega_mf_rad_s, dtype=float)
    thr = STATIC_RATE_RAD_S if static_rate_rad_s is None else float(static_rate_rad_s)
    dt, w = np.diff(t), w_all[1:]  # row j: interval k = j + 1
    f = None if f_mf_m_s2 is None else np.asarray(f_mf_m_s2, dtype=float)[1:]
    static = np.linalg.norm(window_mean_rate(t, w_all, window_s), axis=1) < thr
    positions = []
    for a, b in _runs(static):
        if t[b + 1] - t[a] >= min_position_s:
            weights = dt[a:b + 1] / dt[a:b + 1].sum()
            positions.append(Position(a + 1, b + 1, float(t[a]), float(t[b + 1]), weights @ w[a:b + 1],
                                      None if f is None else weights @ f[a:b + 1]))
    turns = []
    for p, q in zip(positions[:-1], positions[1:]):
        lo, hi = p.last, q.first - 2  # rows of the intervals between the two positions
        if hi < lo:
            continue
        moving_p = np.linalg.norm(w[lo:hi + 1] - p.omega_mf_rad_s, axis=1) >= thr
        moving_q = np.linalg.norm(w[lo:hi + 1] - q.omega_mf_rad_s, axis=1) >= thr
        if moving_p.any() and moving_q.any():
            lo, hi = lo + int(np.argmax(moving_p)), lo + int(len(moving_q) - 1 - np.argmax(moving_q[::-1]))
        if hi < lo:
            lo, hi = p.last, q.first - 2
        quat = integrate(w[lo:hi + 1], dt[lo:hi + 1])
        v = quat[1:]
        n = float(np.linalg.norm(v))
        angle = 2.0 * float(np.arctan2(n, quat[0]))
        axis = v / n if n > 0 else np.array([0.0, 0.0, 1.0])
        turns.append(Turn(lo + 1, hi + 1, float(t[lo]), float(t[hi + 1]), rotations.matrix_from_quaternion_wxyz(quat),
                          angle, axis, float(np.linalg.norm(w[lo:hi + 1], axis=1).max())))
    before = positions[0].start_s - t[0] if positions else t[-1] - t[0]
    after = t[-1] - positions[-1].end_s if positions else 0.0
    obs = observability(turns, min_turn_deg=min_turn_deg, min_axis_separation_deg=min_axis_separation_deg)
    return Trajectory(tuple(positions), tuple(turns), float(before), float(after), thr, obs)


def observability(turns, *, min_turn_deg: float = MIN_TURN_DEG,
                  min_axis_separation_deg: float = MIN_AXIS_SEPARATION_DEG) -> Observability:
    """The verdict on ``R_vf_mf`` from the turns' axes and angles (module docstring)."""
    big = [tr for tr in turns if np.degrees(tr.angle_rad) >= min_turn_deg]
    if not big:
        return Observability("no turn", 0, 0.0, None, 0.0)
    axes = np.array([tr.axis_mf for tr in big])
    cos = np.clip(np.abs(axes @ axes.T), 0.0, 1.0)
    separation = float(np.degrees(np.arccos(cos.min())))
    info = sum(4.0 * np.sin(tr.angle_rad / 2) ** 2 * (np.eye(3) - np.outer(tr.axis_mf, tr.axis_mf)) for tr in big)
    lam, vec = np.linalg.eigh(info)
    weak = vec[:, 0] * (1.0 if vec[np.argmax(np.abs(vec[:, 0])), 0] > 0 else -1.0)  # largest component positive
    if separation < min_axis_separation_deg:
        return Observability("one axis", len(big), separation, weak, 0.0)
    return Observability("observable", len(big), separation, weak, float(np.sqrt(max(lam[0], 0.0) / lam[-1])))
