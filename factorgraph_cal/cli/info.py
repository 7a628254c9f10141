"""``fgcal info``: validate a session and summarize it."""

from __future__ import annotations

import numpy as np

from factorgraph_cal.cli.common import EXIT_OK, printable, _count
from factorgraph_cal.geometry import rotations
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

    fr = s.frames
    secs = np.array([_utc_seconds(t) for t in fr.time_utc])
    order = np.argsort(secs)
    span = secs[order[-1]] - secs[order[0]]
    p(f"frames      {len(fr)}, {fr.time_utc[order[0]]} … {fr.time_utc[order[-1]]} ({span / 60:.1f} min)"
      + (f", {_count(len(set(fr.position.tolist())), 'position')}" if fr.position is not None else ""))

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
    if s.imu is not None:
        p(f"imu         {len(s.imu)} samples")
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
    print(printable("\n".join(out)))
    return EXIT_OK
