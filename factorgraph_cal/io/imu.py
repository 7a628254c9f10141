"""The IMU of a session (session-format.md, "imu.csv and [imu]"): the ``[imu]`` table as an
:class:`~factorgraph_cal.io.model.ImuConfig`, ``imu.csv`` / ``imu.parquet`` as an
:class:`~factorgraph_cal.io.model.Imu` (times parsed at C speed, strictly increasing; finite rates), the
gaps between samples, the frames on the IMU's time axis, and :func:`check_frames_inside`, which the
IMU-alignment step (and ``fgcal info``) calls: no frame may lie outside the IMU's time span.

Errors are :class:`SessionError` naming the file, the row (and CSV line) or key, and what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from factorgraph_cal.io import columnar
from factorgraph_cal.io.model import (_IMU_COLUMNS, Imu, ImuConfig, NominalOrientation, TextColumn, utc_elapsed_ns,
                                      utc_seconds_since)
from factorgraph_cal.io.tables import (
    RawTable,
    SessionError,
    float_column,
    parse_utc,
    read_csv,
    require_columns,
    time_column,
)

GAP_PERIODS = 5.0  # an interval longer than this many nominal periods is a gap (valid, reported)
RATE_MISMATCH = 0.10  # warn when the measured median rate differs from rate_hz by more than this fraction
MAX_RATE_HZ = 100_000.0
MAX_GYRO_RAD_S = 1.0  # bounds of the noise densities, bias sigmas and instabilities (rad/s, rad/s/√Hz)
MAX_ACCEL_M_S2 = 100.0  # ≈ 10 g
MAX_SCALE_PPM = 1e6
MAX_TIME_OFFSET_S = 86_400.0
# the plausible noise densities: 100× below the best gyros (ring lasers, ARW ≈ 1e-4 °/√h ≈ 3e-8 rad/s/√Hz) and
# accelerometers (≈ 1 µg/√Hz ≈ 1e-5 m/s²/√Hz), and above the noisiest MEMS (0.5 °/s/√Hz, 0.1 m/s²/√Hz); beyond
# them the alignment's system is singular (1e-300: no inverse) or carries no information from the IMU
GYRO_NOISE_BOUNDS = (1e-10, 1e-2)  # rad/s/√Hz
ACCEL_NOISE_BOUNDS = (1e-8, 1.0)  # m/s²/√Hz
MIN_NOMINAL_SIGMA_DEG = 1e-6  # 0.0036″: a mounting held tighter than this would only make the system singular
# a sigma that is > 0 (the variable estimated) is at least this; below, its prior's weight is beyond float64
MIN_SIGMAS = {"gyro_bias_sigma_rad_s": 1e-15, "gyro_bias_instability_rad_s": 1e-15, "gyro_scale_sigma_ppm": 1e-6,
              "accel_bias_sigma_m_s2": 1e-12, "time_offset_sigma_s": 1e-9}

_COLUMNS = ("time_utc",) + _IMU_COLUMNS
_NS_PER_DAY = 86_400_000_000_000
_DIGITS = r"^\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}:\d{2}(\.\d{1,9})?"
_UTC_Z, _UTC_NAIVE = _DIGITS + "[Zz]$", _DIGITS + "$"  # the spellings the fast path takes (others: row by row)
_CANONICAL = r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d*[1-9])?Z$"  # parse_utc's output
_ARROW_TO_CANONICAL = (r"^(\d{4}-\d\d-\d\d) (\d\d:\d\d:\d\d)(?:\.0{9}|(\.\d*?)0*)$", r"\1T\2\3Z")


# ============================================================================ [imu]


def parse_imu_config(t, nominal: NominalOrientation) -> ImuConfig:
    """The ``[imu]`` table through session.py's typed TOML access ``t`` (prefix ``imu.``); ``nominal``:
    its R_vf_mf, already read (exactly one of ypr_deg / quaternion_wxyz / rotation)."""
    g, a = MAX_GYRO_RAD_S, MAX_ACCEL_M_S2

    def opt(key, default, **kw):
        v = t.number(key, required=False, **kw)
        return default if v is None else v

    config = ImuConfig(
        rate_hz=t.number("rate_hz", lo=0, lo_open=True, hi=MAX_RATE_HZ, unit="Hz", what="a sample rate"),
        nominal=nominal,
        nominal_sigma_deg=t.plausible("nominal_sigma_deg", (MIN_NOMINAL_SIGMA_DEG, 180.0), "deg", "a sigma"),
        gyro_noise_rad_s_sqrt_hz=t.plausible("gyro_noise_rad_s_sqrt_hz", GYRO_NOISE_BOUNDS, "rad/s/√Hz",
                                             "a gyro noise density"),
        gyro_bias_sigma_rad_s=t.number("gyro_bias_sigma_rad_s", lo=0, hi=g, unit="rad/s", what="a sigma"),
        gyro_bias_instability_rad_s=opt("gyro_bias_instability_rad_s", 0.0, lo=0, hi=g, unit="rad/s per √s",
                                        what="a random-walk density"),
        gyro_scale_sigma_ppm=opt("gyro_scale_sigma_ppm", 0.0, lo=0, hi=MAX_SCALE_PPM, unit="ppm", what="a sigma"),
        accel_noise_m_s2_sqrt_hz=(t.plausible("accel_noise_m_s2_sqrt_hz", ACCEL_NOISE_BOUNDS, "m/s²/√Hz",
                                              "an accelerometer noise density")
                                  if t.has("accel_noise_m_s2_sqrt_hz") else None),
        accel_bias_sigma_m_s2=opt("accel_bias_sigma_m_s2", None, lo=0, hi=a, unit="m/s²", what="a sigma"),
        time_offset_s=opt("time_offset_s", 0.0, lo=-MAX_TIME_OFFSET_S, hi=MAX_TIME_OFFSET_S, unit="s",
                          what="a clock offset"),
        time_offset_sigma_s=opt("time_offset_sigma_s", 0.0, lo=0, hi=MAX_TIME_OFFSET_S, unit="s", what="a sigma"),
    )
    for key, floor in MIN_SIGMAS.items():  # 0 holds (or leaves out) the variable; a positive sigma is a weight
        v = getattr(config, key)
        if v is not None and 0 < v < floor:
            raise t.error(key, f"expected 0 (held) or a sigma of at least {floor:g}, got {v:g}")
    t.warn_unknown()
    return config


# ============================================================================ imu.csv / imu.parquet


def read_imu(path: Path, kind: str, config: ImuConfig, warn) -> Imu:
    """``imu.csv`` (``kind = "csv"``) or ``imu.parquet``: the seven columns, at least 2 samples, times
    strictly increasing, rates and forces finite; warns of gaps (> GAP_PERIODS nominal periods) and of a
    measured rate that is not ``rate_hz``."""
    label = str(path)
    table = _clean_csv(path) if kind == "csv" else None
    if table is not None:  # a plain CSV file, read at C speed: row i is on line i + 2
        names, n, raw = table.column_names, table.num_rows, None
        lines = np.arange(2, n + 2, dtype=np.int64)
    elif kind == "csv":
        raw = read_csv(path, label)
        names, lines, n = list(raw.columns), np.array(raw.lines, dtype=np.int64), raw.n_rows
    else:
        try:
            table = pq.read_table(path)
        except Exception as exc:  # pyarrow raises many types for a damaged file
            raise SessionError(label, "", f"expected a readable Parquet file: {exc}") from None
        names, lines, n, raw = [str(c) for c in table.column_names], None, table.num_rows, None
        if len(set(names)) != len(names):
            dup = next(c for c in names if names.count(c) > 1)
            raise SessionError(label, "header", f"column '{dup}' appears twice")
    require_columns(RawTable(label, kind, dict.fromkeys(names), None), _COLUMNS, (), warn)
    if n < 2:
        raise SessionError(label, "", f"expected at least 2 samples (a sample holds the mean rates since the "
                                      f"previous one), got {n}")
    column = (lambda c: raw.columns[c]) if raw is not None else (lambda c: table.column(c))
    canonical, e_ns = _times(column("time_utc"), label, kind, lines)
    _check_increasing(canonical, e_ns, label, lines)
    if raw is not None:
        values = [float_column(raw, c) for c in _IMU_COLUMNS]
    else:
        values = [_arrow_floats(table.column(c), c, label) for c in _IMU_COLUMNS]
    imu = Imu(canonical, np.stack(values[:3], axis=1), np.stack(values[3:], axis=1), config,
              (e_ns - e_ns[0]) * 1e-9, label, lines)
    _warn_rate_and_gaps(imu, warn)
    return imu


def _clean_csv(path: Path) -> pa.Table | None:
    """imu.csv through Arrow's CSV reader when it is plain — UTF-8 without BOM, NUL, quotes or blank
    lines, a header of distinct names without spaces, the seven columns present, every cell of the six
    numeric ones a finite number — or None: then the guarded :func:`tables.read_csv` reads it and names
    the first bad cell."""
    table = columnar.plain_csv(path, {c: (pa.string() if c == "time_utc" else pa.float64()) for c in _COLUMNS},
                               _COLUMNS)
    if table is None:
        return None
    for c in _IMU_COLUMNS:
        col = table.column(c)
        if col.null_count or not pc.all(pc.is_finite(col)).as_py():
            return None
    return table


def _where(lines, i: int) -> str:
    return f"row {i + 1}" + (f" (line {int(lines[i])})" if lines is not None else "")


def _times(col, label: str, kind: str, lines) -> tuple[tuple[str, ...], np.ndarray]:
    """(canonical ISO strings, elapsed ns from :func:`utc_elapsed_ns`) of the ``time_utc`` column."""
    fast = None
    if isinstance(col, list):
        if all(type(v) is str for v in col):
            fast = _fast_string_times(pa.array(col, pa.string()), col)
    elif pa.types.is_timestamp(col.type) and col.null_count == 0:
        try:
            ns = col.cast(pa.timestamp("ns", tz=col.type.tz)).cast(pa.int64()).to_numpy()
            fast = _canonical_from_posix_ns(ns), ns
        except (pa.ArrowInvalid, OverflowError):
            fast = None
    elif pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
        fast = _fast_string_times(col.combine_chunks(), None)
        if fast is None and kind == "csv":  # the row-by-row reader names the bad cell and its line
            col = col.to_pylist()
    if fast is not None:
        canonical, ns = fast
        days = ns // _NS_PER_DAY
        return canonical, utc_elapsed_ns(days, ns - days * _NS_PER_DAY)
    # row by row: the first bad cell is named (and leap seconds, zone offsets, other spellings are read)
    cells = col if isinstance(col, list) else col.to_pylist()
    canonical = time_column(RawTable(label, kind, {"time_utc": cells}, None if lines is None else list(lines)),
                            "time_utc", unique=False)
    keys = [parse_utc(c)[1] for c in canonical]
    return canonical, utc_elapsed_ns([k[0] for k in keys], [k[1] for k in keys])


def _fast_string_times(arr: pa.Array, cells: list | None):
    """(canonical strings, POSIX ns) of a string column at C speed, or None (the row-by-row path
    decides): every cell ``YYYY-MM-DD[T ]hh:mm:ss[.f…]`` with ``Z`` on all or on none, a valid date."""
    if arr.null_count:
        return None
    trimmed = pc.utf8_trim_whitespace(arr)
    if pc.all(pc.match_substring_regex(trimmed, _UTC_Z)).as_py():
        naive = pc.utf8_slice_codeunits(trimmed, 0, -1)
    elif pc.all(pc.match_substring_regex(trimmed, _UTC_NAIVE)).as_py():
        naive = trimmed
    else:
        return None
    try:
        ts = pc.cast(naive, pa.timestamp("ns"))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None  # an invalid date, second 60, a year beyond 1677 … 2262
    ns = ts.cast(pa.int64()).to_numpy(zero_copy_only=False)
    if pc.all(pc.match_substring_regex(arr, _CANONICAL)).as_py():  # already canonical (as fgcal writes them)
        return (tuple(cells) if cells is not None else TextColumn(arr)), ns
    return _canonical_from_posix_ns(ns), ns


def _canonical_from_posix_ns(ns: np.ndarray) -> "TextColumn":
    """``parse_utc``'s canonical spelling of POSIX ns, ``YYYY-MM-DDThh:mm:ss[.f]Z`` (no trailing zeros)."""
    text = pc.cast(pa.array(ns, pa.timestamp("ns")), pa.string())
    return TextColumn(pc.replace_substring_regex(text, *_ARROW_TO_CANONICAL))


def _check_increasing(canonical, e_ns: np.ndarray, label: str, lines) -> None:
    d = np.diff(e_ns)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        sec = lambda k: int(np.datetime64(canonical[k][:19], "s").astype(np.int64))  # noqa: E731 (no ns overflow)
        if d[i - 1] < 0 and sec(i) > sec(i - 1) + 1:  # beyond int64 ns (292 years) from the first sample: the elapsed time wrapped
            raise SessionError(label, f"{_where(lines, i)} column 'time_utc'",
                               f"expected the times of one recording, got {canonical[i]}, "
                               f"{(sec(i) - sec(0)) / 31_557_600:.4g} years after {_where(lines, 0)} ({canonical[0]})")
        if d[i - 1] < 0 and i >= 2 and e_ns[i] > e_ns[i - 2]:  # row i − 1 jumps ahead of both neighbours: it is the odd one
            raise SessionError(label, f"{_where(lines, i - 1)} column 'time_utc'",
                               f"expected times strictly increasing, got {canonical[i - 1]}, after "
                               f"{_where(lines, i - 2)} ({canonical[i - 2]}) and before {_where(lines, i)} "
                               f"({canonical[i]}): it jumps ahead of both neighbours")
        how = "repeats" if d[i - 1] == 0 else f"steps back {(-d[i - 1]) * 1e-9:.9g} s from"
        raise SessionError(label, f"{_where(lines, i)} column 'time_utc'",
                           f"expected times strictly increasing, got {canonical[i]}, which {how} "
                           f"{_where(lines, i - 1)} ({canonical[i - 1]})")


def _arrow_floats(col: pa.ChunkedArray, name: str, label: str) -> np.ndarray:
    """A numeric Arrow (Parquet, plain CSV) column as float64 at C speed; otherwise (nulls, text, non-finite) the careful
    reader names the first bad row."""
    if (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)) and col.null_count == 0:
        v = col.to_numpy().astype(np.float64)
        if np.all(np.isfinite(v)):
            return v
    return float_column(RawTable(label, "parquet", {name: col.to_pylist()}, None), name)


# ============================================================================ rate and gaps


@dataclass(frozen=True)
class Gap:
    """The interval closed by sample ``row`` (0-based) is longer than GAP_PERIODS nominal periods."""

    row: int
    start_utc: str  # the previous sample
    end_utc: str
    duration_s: float


def nominal_period_s(imu: Imu) -> float:
    """1 / rate_hz of ``[imu]``; without a config, the measured median interval."""
    return 1.0 / imu.config.rate_hz if imu.config is not None else float(np.median(np.diff(imu.t_s)))


def measured_rate_hz(imu: Imu) -> float:
    """1 / median interval between samples."""
    return 1.0 / float(np.median(np.diff(imu.t_s)))


def find_gaps(imu: Imu, periods: float = GAP_PERIODS) -> list[Gap]:
    """Intervals ``t_s[k] − t_s[k−1] > periods · nominal period``."""
    dt = np.diff(imu.t_s)
    return [Gap(int(k), imu.time_utc[k - 1], imu.time_utc[k], float(dt[k - 1]))
            for k in (np.flatnonzero(dt > periods * nominal_period_s(imu)) + 1).tolist()]


def _warn_rate_and_gaps(imu: Imu, warn) -> None:
    rate, nominal = measured_rate_hz(imu), imu.config.rate_hz
    if abs(rate / nominal - 1.0) > RATE_MISMATCH:
        warn(f"{imu.source}: the samples come at {rate:.6g} Hz (median interval), not at [imu] rate_hz = "
             f"{nominal:g} Hz")
    gaps = find_gaps(imu)
    if gaps:
        first, longest = gaps[0], max(gaps, key=lambda g: g.duration_s)
        warn(f"{imu.source}: {len(gaps)} gap(s) longer than {GAP_PERIODS:g} sample periods "
             f"({GAP_PERIODS / nominal:.4g} s), {sum(g.duration_s for g in gaps):.6g} s in all: the first "
             f"before {imu.where(first.row)} ({first.start_utc} … {first.end_utc}, {first.duration_s:.6g} s), "
             f"the longest before {imu.where(longest.row)} ({longest.duration_s:.6g} s); the calibration "
             "integrates across them")


# ============================================================================ frames and the IMU's span


def frame_times_s(session) -> np.ndarray:
    """The frames' times on the IMU's axis ``t_s``: ``(t_frame − t_imu[0]) + time_offset_s`` (the offset
    is IMU clock − frame clock), in elapsed SI seconds."""
    imu = session.imu
    offset = imu.config.time_offset_s if imu.config is not None else 0.0
    return utc_seconds_since(session.frames.time_utc, imu.time_utc[:1]) + offset


def frames_outside(session) -> np.ndarray:
    """Row indices (in frames.csv) of the frames before the first or after the last IMU sample."""
    t = frame_times_s(session)
    return np.flatnonzero((t < session.imu.t_s[0]) | (t > session.imu.t_s[-1]))


def frames_outside_error(session) -> SessionError | None:
    """The error :func:`check_frames_inside` raises, or None when every frame is inside the span."""
    out = frames_outside(session)
    if not out.size:
        return None
    imu, fr = session.imu, session.frames
    t = frame_times_s(session)
    early = out[t[out] < imu.t_s[0]]
    before = bool(early.size)
    i = int(early[np.argmin(t[early])]) if before else int(out[np.argmax(t[out])])  # the farthest out
    row = 0 if before else len(imu) - 1
    offset = imu.config.time_offset_s if imu.config is not None else 0.0
    more = f" ({len(out)} frames in all)" if len(out) > 1 else ""
    return SessionError(imu.source or "imu", imu.where(row),
                        f"the IMU's samples {'begin' if before else 'end'} at {imu.time_utc[row]}, "
                        f"{'after' if before else 'before'} frame {int(fr.frame[i])} (frames.csv row {i + 1}, "
                        f"{fr.time_utc[i]}){more}; expected every frame inside the IMU's time span "
                        f"{imu.time_utc[0]} … {imu.time_utc[-1]}"
                        + (f" (with time_offset_s = {offset:g})" if offset else ""))


def check_frames_inside(session) -> None:
    """Raise :class:`SessionError` naming the IMU file, its first or last row and the frame when a frame
    lies outside the IMU's time span (the IMU-alignment step cannot use such a session)."""
    if session.imu is None:
        raise SessionError(Path(session.path or ".") / "imu.csv", "", "the session has no IMU samples; expected "
                           "imu.csv (or imu.parquet) with an [imu] table in session.toml")
    err = frames_outside_error(session)
    if err is not None:
        raise err
