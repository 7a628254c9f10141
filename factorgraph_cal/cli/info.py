"""``fgcal info``: validate a session and summarize it."""

from __future__ import annotations

import numpy as np

from factorgraph_cal.analysis.imu_trajectory import EARTH_RATE_RAD_S, WINDOW_S, analyze, static_threshold_rad_s
from factorgraph_cal.cli.common import EXIT_OK, printable, _count
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.imu import GAP_PERIODS, find_gaps, frames_outside, frames_outside_error, measured_rate_hz
from factorgraph_cal.io.model import rate_k_per_h
from factorgraph_cal.io.session import read_session
from factorgraph_cal.io.tables import parse_utc
from factorgraph_cal.sky.astrometry import AstrometryError, as_utc_time, earth_orientation


def _utc_seconds(canonical: str) -> float:
    _, (days, ns) = parse_utc(canonical)
    return days * 86400.0 + ns * 1e-9


def cmd_info(args) -> int:
    """Validate a session and summarize it."""
    s = read_session(args.session)
    out = []
    p = out.append
    p(f"session     {s.name}  ({s.path})")
    lat, lon = s.site.latitude_deg, s.site.longitude_deg
    p(f"site        {abs(lat):.5f}° {'N' if lat >= 0 else 'S'}, {abs(lon):.5f}° {'E' if lon >= 0 else 'W'}, "
      f"{s.site.height_m:.1f} m above WGS84")
    w = s.weather
    parts = []
    for value, fmt in ((w.pressure_hpa, "{:.1f} hPa"), (w.temperature_c, "{:.1f} °C"),
                       (w.relative_humidity, "RH {:.2f}"), (w.wavelength_um, "λ {:.3f} µm")):
        if value is not None:
            parts.append(fmt.format(value))
    p(f"weather     {', '.join(parts) if parts else 'not given'}"
      f"{'' if all(v is not None for v in vars(w).values()) else '  (missing values: standard atmosphere)'}")
    if s.earth_orientation is not None:
        e = s.earth_orientation
        p(f"EOP         given in session.toml: UT1−UTC {e.dut1_s:+.4f} s, xp {e.xp_arcsec:.4f}″, yp {e.yp_arcsec:.4f}″")
    else:
        try:
            eop = earth_orientation(as_utc_time(list(s.frames.time_utc))).summary()
            p(f"EOP         {eop['source']}: UT1−UTC {eop['dut1_s'][0]:+.4f} … {eop['dut1_s'][1]:+.4f} s, "
              f"xp {eop['xp_arcsec'][0]:.4f}″, yp {eop['yp_arcsec'][0]:.4f}″")
        except AstrometryError as exc:
            p(f"EOP         NOT AVAILABLE: {exc}")

    p(f"cameras     {len(s.cameras)} (reference: {s.reference_camera.id})")
    p(f"  {'id':<10} {'sensor px':>11} {'pixel µm':>8} {'F mm':>9} {'FOV deg':>13} {'nominal ψ, ϑ, γ deg':>26}")
    for c in s.cameras:
        f_px = c.focal_length_mm / (c.pixel_size_um * 1e-3)
        fov = [np.degrees(2 * np.arctan(n / 2 / f_px)) for n in (c.width_px, c.height_px)]
        ypr = rotations.ypr_deg_from_matrix(c.R_vf_cam_nominal) + 0.0  # no "-0.00"
        p(f"  {c.id:<10} {f'{c.width_px}×{c.height_px}':>11} {c.pixel_size_um:>8.2f} {c.focal_length_mm:>9.3f} "
          f"{f'{fov[0]:.2f}×{fov[1]:.2f}':>13} {f'{ypr[0]:.2f}, {ypr[1]:.2f}, {ypr[2]:.2f}':>26}")

    offsets = [c for c in s.cameras if c.time_offset_s != 0 or c.time_offset_sigma_s is not None]
    if offsets:
        p("time offset prior (mid-exposure − frame time): " + ", ".join(
            f"{c.id} {c.time_offset_s * 1e3:+.1f} ms"
            + (f" ± {c.time_offset_sigma_s * 1e3:.1f} ms" if c.time_offset_sigma_s is not None
               else " (σ: the calibration's default)") for c in s.cameras))

    fr = s.frames
    secs = np.array([_utc_seconds(t) for t in fr.time_utc])
    order = np.argsort(secs)
    span = secs[order[-1]] - secs[order[0]]
    p(f"frames      {len(fr)}, {fr.time_utc[order[0]]} … {fr.time_utc[order[-1]]} ({span / 60:.1f} min)"
      + (f", {_count(len(set(fr.position.tolist())), 'position')}" if fr.position is not None else ""))
    out.extend(_temperature_lines(s))

    d = s.detections
    if d is not None and len(d):
        ident = d.identified
        p(f"detections  {len(d)}, identified {ident.sum()} ({100 * ident.mean():.1f} %)")
        cat = s.catalog() if ident.any() else None
        p(f"  {'camera':<10} {'detections':>10} {'identified':>11} {'per frame':>9} {'frames':>7} {'mag range':>14}")
        for c in s.cameras:
            m = d.camera == c.id
            n_frames = len(np.unique(d.frame[m]))
            mags = ""
            if cat is not None and (m & ident).any():
                mag = cat.mag[cat.index_of(d.star_id[m & ident])]
                mags = f"{mag.min():.2f} … {mag.max():.2f}"
            per_frame = m.sum() / n_frames if n_frames else 0.0
            frac = f"{100 * ident[m].mean():.1f} %" if m.any() else "—"
            p(f"  {c.id:<10} {int(m.sum()):>10} {frac:>11} {per_frame:>9.1f} {n_frames:>7} {mags:>14}")
    else:
        p("detections  none (images only: run fgcal detect)")
    if s.images:
        counts = {c.id: sum(1 for k in s.images if k[0] == c.id) for c in s.cameras}
        p("images      " + ", ".join(f"{k}: {v}" for k, v in counts.items()))
    if s.stars is not None:
        p(f"stars.csv   {len(s.stars)} entries override or extend the bundled catalog")
    imu_error = None
    if s.imu is not None:
        lines, imu_error = _imu_lines(s)
        out.extend(lines)
    if s.truth is not None:
        p(f"truth       {_count(len(s.truth.cameras), 'camera')}, {_count(len(s.truth.frames), 'frame')} "
          "(simulated session)")
        if s.truth.frames and s.truth.cameras:
            p("  optical axis zenith angle over the frames (true attitudes):")
            R_enu_vf = np.array([f.R_enu_vf for f in s.truth.frames])
            for tc in s.truth.cameras:
                up = (R_enu_vf @ tc.R_vf_cam)[:, 2, 2]  # ENU up-component of the boresight
                z = np.degrees(np.arccos(np.clip(up, -1, 1)))
                p(f"  {tc.id:<10} {z.min():6.2f}° … {z.max():6.2f}°")
        if (rig := s.truth.rig()) is not None:
            p(f"  rig (true; F and R_vf_cam at {rig.reference_temperature_c:.2f} °C): " + "; ".join(
                f"{c.id} {c.focal_length_ppm_per_k:g} ppm/K, "
                f"[{', '.join(f'{v / ARCSEC_RAD + 0.0:.2f}' for v in c.rotation_rad_per_k)}]″/K, "
                f"δ {c.time_offset_s * 1e3:+.1f} ms" for c in (rig.camera(cid) for cid in s.camera_ids)))
    print(printable("\n".join(out)))
    if imu_error is not None:
        raise imu_error  # frames outside the IMU's span: exit 2, the file and row named
    return EXIT_OK


def _temperature_lines(s) -> list[str]:
    """The rig's temperature: the session's note (range first … last frame, rate, interpolated frames), the
    files it came from and, where temperatures.csv makes the cameras differ, one line per camera."""
    note = s.temperature_note()
    if note is None:
        return []
    src = [name for name, given in (("frames.csv temperature_c", s.frames.temperature_c is not None),
                                    ("temperatures.csv", s.temperatures is not None)) if given]
    out = [f"temperature {note.removeprefix('temperature ')}",
           f"  from {' and '.join(src)}" + (" (temperatures.csv rules where it lists a camera)" if len(src) == 2 else "")
           + "; a missing cell is interpolated linearly in time per camera, held constant beyond the ends"]
    T = s.rig_temperature_c()
    interp = s.temperature_interpolated()
    if T.shape[1] > 1 and not all(np.array_equal(T[:, 0], T[:, j]) for j in range(T.shape[1])):
        t_s = np.array([_utc_seconds(t) for t in s.frames.time_utc])
        for j, c in enumerate(s.cameras):
            rec = ~interp[:, j]
            rate = rate_k_per_h(t_s[rec], T[rec, j])
            out.append(f"  {c.id:<10} {T[:, j].min():7.2f} … {T[:, j].max():7.2f} °C, "
                       f"{'rate n/a' if rate is None else f'{rate:+.2f} K/h'}, {int(rec.sum())} of {len(rec)} recorded")
    return out


def _imu_lines(s):
    """The IMU section: rate, span, gaps, frames, positions and turns (gyros only), observability of
    R_vf_mf; and the error of :func:`io.imu.check_frames_inside` (None when every frame is inside)."""
    imu, c = s.imu, s.imu.config
    out = []
    p = out.append
    p(f"imu         {len(imu)} samples, {c.rate_hz:g} Hz nominal, {measured_rate_hz(imu):.6g} Hz measured (median), "
      f"{imu.time_utc[0]} … {imu.time_utc[-1]} ({imu.t_s[-1] / 60:.1f} min)")
    ypr = rotations.ypr_deg_from_matrix(c.R_vf_mf_nominal) + 0.0
    p(f"  nominal   R_vf_mf ψ, ϑ, γ = {ypr[0]:.2f}, {ypr[1]:.2f}, {ypr[2]:.2f} deg (σ {c.nominal_sigma_deg:g}°), "
      f"time offset {c.time_offset_s:g} s")
    gaps = find_gaps(imu)
    limit = f"{GAP_PERIODS:g} periods ({GAP_PERIODS / c.rate_hz:.4g} s)"
    if gaps:
        g = max(gaps, key=lambda g: g.duration_s)
        p(f"  gaps      {len(gaps)} longer than {limit}, {sum(x.duration_s for x in gaps):.6g} s in all; the longest "
          f"{g.duration_s:.6g} s before {imu.where(g.row)} ({g.start_utc} … {g.end_utc})")
    else:
        p(f"  gaps      none longer than {limit}")
    n_out = len(frames_outside(s))
    p(f"  frames    {'all ' + str(len(s.frames)) + ' inside' if not n_out else f'{n_out} of {len(s.frames)} OUTSIDE'}"
      " the IMU's time span")
    tr = analyze(imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, static_rate_rad_s=static_threshold_rad_s(
        c.gyro_noise_rad_s_sqrt_hz))
    p(f"  positions {len(tr.positions)} static (|ω| < {np.degrees(tr.static_rate_rad_s):.2f} °/s over {WINDOW_S:g} s; "
      f"t from the first sample; the Earth rate is {np.degrees(EARTH_RATE_RAD_S) * 3600:.2f} °/h)")
    for i, q in enumerate(tr.positions):
        f = "" if q.f_mf_m_s2 is None else f", |f| {np.linalg.norm(q.f_mf_m_s2):.4f} m/s²"
        p(f"    P{i + 1:<3} {q.start_s:9.2f} … {q.end_s:9.2f} s ({q.duration_s:8.2f} s), "
          f"|ω| {np.degrees(np.linalg.norm(q.omega_mf_rad_s)) * 3600:.2f} °/h{f}")
    p(f"  turns     {len(tr.turns)}" + (" (angle about the axis in MF, from the gyros)" if tr.turns else ""))
    for i, t in enumerate(tr.turns):
        axis = ", ".join(f"{v + 0.0:+.4f}" for v in t.axis_mf)
        p(f"    T{i + 1:<3} {np.degrees(t.angle_rad):9.4f}° about ({axis}), {t.start_s:.2f} … {t.end_s:.2f} s "
          f"({t.duration_s:.2f} s), peak {np.degrees(t.peak_rate_rad_s):.3f} °/s")
    if tr.moving_before_s > WINDOW_S or tr.moving_after_s > WINDOW_S:
        p(f"  moving    {tr.moving_before_s:.2f} s before the first position, {tr.moving_after_s:.2f} s after the last")
    p(f"  R_vf_mf   {tr.observability.describe()}")
    return out, frames_outside_error(s)
