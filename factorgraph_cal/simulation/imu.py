"""The simulated IMU (issue 19, method.md §10): imu.csv and the ``[imu]`` tables of a simulated session.

Trajectory (``MountTrajectory``): the mount holds ``R_enu_vf = R_p`` during position p (``[start_p, end_p]``,
the frames' span), and turns to the next position in ``scene.turn_s`` about one fixed axis with a cosine
profile (rate 0 at both ends):

    R_enu_vf(t) = R_p Exp(σ(τ) φ_p),   φ_p = Log(R_pᵀ R_{p+1}),   σ(τ) = (1 − cos πτ) / 2,   τ = (t − end_p) / turn_s

and is static at the first (last) position before (after) them.  In inertial space MF turns with the Earth:

    R_i_mf(t) = R_i_enu(t) R_enu_vf(t) R_vf_mf                    (sky.earth_rotation.R_i_enu: GCRS, IAU 2006/2000A)

Samples at ``t_k`` (``imu.rate_hz``, from ``IMU_MARGIN_S`` before the first frame to as long after the last; the
frames' times are sample times when the rate divides the frame period), each the mean over ``(t_{k−1}, t_k]``:

    ω_k = Log(R_i_mf(t_{k−1})ᵀ R_i_mf(t_k)) / Δt_k                  (exact: Π Exp(ω_k Δt_k) = R_i_mf(t_0)ᵀ R_i_mf(t_K))
    ω̃_k = (1 + s_g) ⊙ ω_k + b_g(t_k) + N_g / √Δt_k · ξ_k            (scale factor s_g, bias b_g, angle random walk)
    f̃_k = ½ (R_mf_enu(t_{k−1}) + R_mf_enu(t_k)) (0, 0, g) + b_a + N_a / √Δt_k · ζ_k

g is the normal gravity at the site (gravitation and the centrifugal term together, along the geodetic
up; the deflection of the vertical left out); the IMU sits at the mount's centre of rotation, so turns add
no linear acceleration; the mean over an interval is the trapezoid of its ends (exact at rest, ≈ 1e-7 m/s²
during a 3 °/s turn).  s_g ~ N(0, (gyro_scale_sigma_ppm 1e-6)²), b_g ~ N(0, gyro_bias_sigma_rad_s²) and
b_a ~ N(0, accel_bias_sigma_m_s2²) per axis, constant over the night (with ``gyro_bias_instability_rad_s``
q > 0 the gyro bias walks: ``b_g(t_k) = b_g + q Σ_{j≤k} √Δt_j η_j``, η ~ N(0, I) drawn after ξ, ζ); ξ, ζ ~ N(0, I).  All are drawn, in
that order, from the IMU's own generator ``default_rng([seed, IMU_STREAM])`` whatever the sigmas are, so
the stars of a session are those of the same configuration without ``[imu]``, and setting one error to 0
leaves the others as they were.  Written values are rounded to ``GYRO_DIGITS`` / ``ACC_DIGITS``
significant digits and times to the microsecond, so the bytes do not depend on the last bits of the
machine's arithmetic (except for a value within an ulp of a rounding boundary).
"""

from __future__ import annotations

from dataclasses import dataclass

import erfa
import numpy as np
from astropy import units as u

from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.model import Imu, ImuConfig, NominalOrientation
from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.sky.earth_rotation import R_i_enu

IMU_STREAM = 19  # the IMU's generator: numpy.random.default_rng([seed, IMU_STREAM])
GYRO_DIGITS = 12  # significant digits of gyro_*_rad_s (static Earth rate: ≈ 4e-16 rad/s)
ACC_DIGITS = 10  # significant digits of acc_*_m_s2 (≈ 1e-9 m/s²)
IMU_MARGIN_S = 1.0  # the IMU records from this long before the first frame to this long after the last
MAX_IMU_SAMPLES = 10_000_000  # a night of 8 h at 100 Hz is 2.9 M
#: the ``[imu]`` keys of a simulation configuration (presets/paper-imu.toml)
CONFIG_KEYS = ("rate_hz", "ypr_deg", "nominal_ypr_deg", "nominal_sigma_deg", "gyro_noise_rad_s_sqrt_hz",
               "gyro_bias_sigma_rad_s", "gyro_scale_sigma_ppm", "accel_noise_m_s2_sqrt_hz", "accel_bias_sigma_m_s2",
               "clock_offset_s", "time_offset_sigma_s",  # optional (0: no offset, not estimated)
               "gyro_bias_instability_rad_s")  # optional (0: a constant bias)


class ImuConfigError(ValueError):
    """The ``[imu]`` table of a simulation configuration is incomplete or inconsistent (names the key)."""


# ============================================================================ trajectory


@dataclass(frozen=True, eq=False)
class MountTrajectory:
    """Static positions ``R_p`` over ``[start_s[p], end_s[p]]`` (seconds from ``scene.start_utc``) and
    cosine-profile turns between them (module docstring)."""

    start_s: np.ndarray  # (P,)
    end_s: np.ndarray  # (P,)
    R_enu_vf_pos: np.ndarray  # (P, 3, 3)
    wobble_rad: float = 0.0  # the mount's wobble about VF x during a position (amplitude)
    wobble_period_s: float = 60.0

    @property
    def turn_rotvec_vf(self) -> np.ndarray:
        """``(P − 1, 3)`` φ_p = Log(R_pᵀ R_{p+1}), rad, in VF (at either end of the turn)."""
        R = self.R_enu_vf_pos
        return rotations.log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:]).reshape(-1, 3)

    @property
    def turn_rotvec_enu(self) -> np.ndarray:
        """``(P − 1, 3)`` the turns' rotation vectors in ENU, ``R_p φ_p`` (fixed during the turn), rad."""
        return np.einsum("pij,pj->pi", self.R_enu_vf_pos[:-1], self.turn_rotvec_vf)

    def R_enu_vf(self, t_s) -> np.ndarray:
        """``(n, 3, 3)`` the mount's attitude at ``t_s`` (seconds from the scene's start)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        p = np.clip(np.searchsorted(self.start_s, t, side="right") - 1, 0, len(self.start_s) - 1)
        out = self.R_enu_vf_pos[p].copy()
        if self.wobble_rad > 0:  # R_p Exp(w(t) e_x), w = a sin(2π n τ), n whole periods: 0 at both ends
            inside = np.flatnonzero((t >= self.start_s[p]) & (t <= self.end_s[p]))
            pi = p[inside]
            dur = self.end_s[pi] - self.start_s[pi]
            n = np.maximum(1, np.round(dur / self.wobble_period_s))
            w = self.wobble_rad * np.sin(2 * np.pi * n * (t[inside] - self.start_s[pi]) / np.where(dur > 0, dur, 1))
            out[inside] = out[inside] @ rotations.exp_so3(w[:, None] * np.array([1.0, 0.0, 0.0]))
        turning = np.flatnonzero((t > self.end_s[p]) & (p < len(self.start_s) - 1))
        if turning.size:
            pt = p[turning]
            tau = (t[turning] - self.end_s[pt]) / (self.start_s[pt + 1] - self.end_s[pt])
            sigma = 0.5 * (1.0 - np.cos(np.pi * tau))
            out[turning] = self.R_enu_vf_pos[pt] @ rotations.exp_so3(sigma[:, None] * self.turn_rotvec_vf[pt])
        return out


def mount_trajectory(durations_s, turn_s: float, R_enu_vf_pos, wobble_deg: float = 0.0,
                     wobble_period_s: float = 60.0) -> MountTrajectory:
    """The positions of ``simulate._timeline``: position p from ``t0_p`` for ``duration_s``, then a turn of
    ``turn_s``: ``t0_{p+1} = t0_p + duration_p + turn_s``, ``t0_0 = 0``; ``wobble_deg`` > 0: the mount
    rocks about VF x during the positions, ``a sin(2π n τ)`` over the position (n ≈ duration / period
    whole periods, so the wobble is 0 where the turns start and end) — the frames then see a varying
    rate, which makes a clock offset between the IMU and the frames observable."""
    d = np.asarray(durations_s, dtype=float)
    start = np.concatenate([[0.0], np.cumsum(d + turn_s)[:-1]])
    return MountTrajectory(start, start + d, np.asarray(R_enu_vf_pos, dtype=float).reshape(-1, 3, 3),
                           float(np.radians(wobble_deg)), float(wobble_period_s))


# ============================================================================ measurements


def mean_rates_mf(R_i_mf, dt_s) -> np.ndarray:
    """``(n − 1, 3)`` mean inertial rates in MF over each interval: ``Log(R_i_mf[k−1]ᵀ R_i_mf[k]) / Δt_k``."""
    R = np.asarray(R_i_mf, dtype=float)
    return rotations.log_so3(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / np.asarray(dt_s, dtype=float)[:, None]


def normal_gravity_m_s2(latitude_deg: float, height_m: float) -> float:
    """WGS84 normal gravity (Somigliana) with the free-air term: ``γ = γ_e (1 + k sin²B) / √(1 − e² sin²B)
    − 3.086e-6 h`` m/s² (gravitation and centrifugal acceleration together, along the ellipsoid's normal)."""
    s2 = np.sin(np.radians(latitude_deg)) ** 2
    return float(9.7803253359 * (1 + 0.00193185265241 * s2) / np.sqrt(1 - 0.00669437999013 * s2) - 3.086e-6 * height_m)


def round_significant(x, digits: int) -> np.ndarray:
    """Each value rounded to ``digits`` significant decimal digits (through its text, so exactly)."""
    a = np.asarray(x, dtype=float)
    return np.array([float(f"{v:.{digits - 1}e}") for v in a.ravel()]).reshape(a.shape)


def canonical_utc(start_iso: str, offset_us) -> tuple[str, ...]:
    """``start_iso`` (canonical ``...Z``) + integer microseconds → canonical UTC strings (as io.tables.parse_utc
    writes them: trailing zeros of the fraction dropped).  No leap second may fall in between."""
    t = np.datetime64(start_iso.rstrip("Z"), "us") + np.asarray(offset_us, dtype=np.int64).astype("timedelta64[us]")
    text = np.char.rstrip(np.char.rstrip(np.datetime_as_string(t, unit="us"), "0"), ".")
    return tuple(f"{s}Z" for s in text.tolist())


@dataclass(frozen=True, eq=False)
class ImuSimulation:
    imu: Imu  # the samples, rounded as written, with session.toml's [imu] (Imu.config)
    truth_table: dict  # truth.toml [imu]
    settings: dict  # truth.toml [simulation.imu]
    trajectory: MountTrajectory
    t_s: np.ndarray  # (K + 1,) seconds from the scene's start: t_{−1} (the first interval's start), t_0 … t_K


def _tai_minus_utc_s(t) -> float:
    """ΔAT (s) on the UTC date of ``t``."""
    ymd = t.ymdhms
    return float(erfa.dat(int(ymd.year), int(ymd.month), int(ymd.day), 0.0))


def _vec(cfg: dict, key: str, n: int) -> np.ndarray:
    v = cfg.get(key)
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v)):
        raise ImuConfigError(f"simulation config: key 'imu.{key}' expected {n} finite numbers, got {v!r}")
    return np.array(v, dtype=float)


def _num(cfg: dict, key: str, lo: float = 0.0, positive: bool = False) -> float:
    v = cfg.get(key)
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < lo
            or (positive and not v > 0)):
        raise ImuConfigError(f"simulation config: key 'imu.{key}' expected a finite number "
                             f"{'> 0' if positive else f'>= {lo:g}'}, got {v!r}")
    return float(v)


def simulate_imu(imu_cfg: dict, trajectory: MountTrajectory, start_iso: str, site, frame_offsets_s,
                 seed: int) -> ImuSimulation:
    """imu.csv and the [imu] tables for the configuration's ``[imu]`` table ``imu_cfg`` (module docstring);
    ``start_iso``: the canonical ``scene.start_utc``; ``frame_offsets_s``: the frames' times from it."""
    first_frame_s, last_frame_s = float(frame_offsets_s[0]), float(frame_offsets_s[-1])
    if not isinstance(imu_cfg, dict):
        raise ImuConfigError(f"simulation config: key 'imu' expected a table, got {imu_cfg!r}")
    rate = _num(imu_cfg, "rate_hz", positive=True)
    sig = {k: _num(imu_cfg, k) for k in ("nominal_sigma_deg", "gyro_noise_rad_s_sqrt_hz", "gyro_bias_sigma_rad_s",
                                         "gyro_scale_sigma_ppm", "accel_noise_m_s2_sqrt_hz", "accel_bias_sigma_m_s2")}
    clock = {k: _num(imu_cfg, k) if k in imu_cfg else 0.0 for k in ("time_offset_sigma_s", "gyro_bias_instability_rad_s")}
    clock["clock_offset_s"] = float(imu_cfg.get("clock_offset_s", 0.0))
    if not (np.isfinite(clock["clock_offset_s"]) and abs(clock["clock_offset_s"]) < IMU_MARGIN_S):
        raise ImuConfigError(f"simulation config: key 'imu.clock_offset_s' expected a number of seconds within "
                             f"±{IMU_MARGIN_S:g} (the IMU's margin around the frames), got {imu_cfg['clock_offset_s']!r}")
    R_vf_mf = rotations.matrix_from_ypr_deg(_vec(imu_cfg, "ypr_deg", 3))
    nominal_ypr = _vec(imu_cfg, "nominal_ypr_deg", 3)

    # sample times: integer microseconds from the scene's start
    t0_us = int(round((first_frame_s - IMU_MARGIN_S) * 1e6))
    n = int(np.ceil((last_frame_s - first_frame_s + 2 * IMU_MARGIN_S) * rate - 1e-9)) + 1
    if n > MAX_IMU_SAMPLES:
        raise ImuConfigError(f"simulation config: key 'imu.rate_hz' {rate:g} gives {n} samples over the night; "
                             f"expected at most {MAX_IMU_SAMPLES}")
    k = np.arange(-1, n)
    t_us = t0_us + np.round(k * (1e6 / rate)).astype(np.int64)
    if np.any(np.diff(t_us) <= 0):
        raise ImuConfigError(f"simulation config: key 'imu.rate_hz' {rate:g} expected at most 1 MHz "
                             "(samples are written to the microsecond)")
    t_s = t_us * 1e-6
    dt_s = np.diff(t_us) * 1e-6
    t_first = am.as_utc_time(start_iso) + (t_us[0] * 1e-6) * u.s
    t_last = am.as_utc_time(start_iso) + (t_us[-1] * 1e-6) * u.s
    if _tai_minus_utc_s(t_first) != _tai_minus_utc_s(t_last):
        raise ImuConfigError("simulation config: the IMU's span crosses a leap second, which is not simulated")
    times = am.as_utc_time(start_iso) + t_s * u.s

    R_enu_vf = trajectory.R_enu_vf(t_s)
    R_enu_mf = R_enu_vf @ R_vf_mf
    omega_mf_rad_s = mean_rates_mf(R_i_enu(times, site) @ R_enu_mf, dt_s)
    g = normal_gravity_m_s2(site.latitude_deg, site.height_m)
    f_end = g * R_enu_mf[:, 2, :]  # rows: R_mf_enu (0, 0, g) at each t_k
    f_mf_m_s2 = 0.5 * (f_end[:-1] + f_end[1:])

    rng = np.random.default_rng([int(seed), IMU_STREAM])
    scale = sig["gyro_scale_sigma_ppm"] * 1e-6 * rng.standard_normal(3)
    b_g = sig["gyro_bias_sigma_rad_s"] * rng.standard_normal(3)
    b_a = sig["accel_bias_sigma_m_s2"] * rng.standard_normal(3)
    xi = rng.standard_normal((n, 3))
    zeta = rng.standard_normal((n, 3))
    q = clock["gyro_bias_instability_rad_s"]
    b_t = b_g[None, :]  # the bias over each sample: constant, or b_g + q W(t) (drawn last, only when asked)
    if q > 0:
        b_t = b_g + q * np.cumsum(np.sqrt(dt_s)[:, None] * rng.standard_normal((n, 3)), axis=0)
    gyro = (1.0 + scale) * omega_mf_rad_s + b_t + (sig["gyro_noise_rad_s_sqrt_hz"] / np.sqrt(dt_s))[:, None] * xi
    acc = f_mf_m_s2 + b_a + (sig["accel_noise_m_s2_sqrt_hz"] / np.sqrt(dt_s))[:, None] * zeta

    config = ImuConfig(
        rate_hz=rate, nominal=NominalOrientation("ypr_deg", tuple(float(v) for v in nominal_ypr)),
        nominal_sigma_deg=sig["nominal_sigma_deg"], gyro_noise_rad_s_sqrt_hz=sig["gyro_noise_rad_s_sqrt_hz"],
        gyro_bias_sigma_rad_s=sig["gyro_bias_sigma_rad_s"], gyro_bias_instability_rad_s=q,
        gyro_scale_sigma_ppm=sig["gyro_scale_sigma_ppm"], accel_noise_m_s2_sqrt_hz=sig["accel_noise_m_s2_sqrt_hz"],
        accel_bias_sigma_m_s2=sig["accel_bias_sigma_m_s2"], time_offset_s=0.0,
        time_offset_sigma_s=clock["time_offset_sigma_s"])
    # the IMU's clock runs clock_offset_s ahead of the frames': a sample taken at t is stamped t + offset
    stamp_us = t_us[1:] + int(round(clock["clock_offset_s"] * 1e6))
    imu = Imu(canonical_utc(start_iso, stamp_us), round_significant(gyro, GYRO_DIGITS),
              round_significant(acc, ACC_DIGITS), config=config, t_s=(t_us[1:] - t_us[1]) * 1e-6)
    truth_table = {"rotation_vf_mf": [[float(v) for v in row] for row in R_vf_mf],
                   "gyro_bias_rad_s": [float(v) for v in b_g], "accel_bias_m_s2": [float(v) for v in b_a],
                   "gyro_scale_ppm": [float(v) for v in scale * 1e6],
                   **({"time_offset_s": round(clock["clock_offset_s"], 6)} if clock["clock_offset_s"] else {})}
    if q > 0:  # the walk at the frames (the sample holding each frame time)
        k_at = np.clip(np.searchsorted(t_s[1:], np.asarray(frame_offsets_s, dtype=float), side="left"), 0, n - 1)
        truth_table["gyro_bias_at_frames_rad_s"] = [[float(v) for v in row] for row in b_t[k_at]]
    settings = {"stream": [int(seed), IMU_STREAM], "gravity_m_s2": g, "turn_profile": "cosine",
                "margin_s": IMU_MARGIN_S, "gyro_digits": GYRO_DIGITS, "acc_digits": ACC_DIGITS}
    return ImuSimulation(imu, truth_table, settings, trajectory, t_s)
