"""Interactive residual inspection in rerun: a recording (.rrd) of a calibration, and its viewer.

:func:`record` writes, headless, from the calibration's detection record (residuals.py: one row per
identified detection with its residual, weight and status; nothing is recomputed), the results dict
(results.json) and, when given, the session (for its images and its unidentified detections).

Time lines: ``frame`` (sequence: the session's frame number) and ``utc`` (timestamp of the frame).
Entity paths (``<cam>`` is a camera id; rerun's 2-D image space has pixel *corners* at integers, so
every raster position is logged as ``(x + 0.5, y + 0.5)``: the session's raster origin is the centre
of the first pixel):

* ``<cam>/image`` — the frame (when the session has one), as an 8-bit JPEG stretched between the
  1st and 99.9th percentile (display only);
* ``<cam>/image/sensor`` — static: the sensor outline (so a session without images has a view);
* ``<cam>/image/detected`` — every detection of the frame (identified or not), measured centroid;
* ``<cam>/image/predicted`` — where the calibration predicts each identified star (catalog
  direction through R_enu_vf, R_vf_cam, image motion and intrinsics);
* ``<cam>/image/residuals`` — arrows from predicted to measured, the ideal-plane residual m − q
  times ``arrow_scale`` (recorded in ``/info``; default so that the 90th-percentile residual is 4 %
  of the sensor width); grey used, red down-weighted, magenta misidentified, orange otherwise excluded;
* ``<cam>/image/outliers`` — the down-weighted stars (status ``outlier``; measured centroid), labelled
  with their id;
* ``<cam>/image/misidentified`` — the misidentified stars (status ``misidentified``: the catalog star
  more than 1° from the detection; measured centroid), labelled with their id;
* ``rms/<cam>`` — per-frame residual RMS per axis (px) of the used stars;
* ``attitude/psi_deg``, ``attitude/theta_deg``, ``attitude/gamma_deg`` — ψ, ϑ, γ of R_enu_vf per frame;
* ``world`` — the 3-D view, ENU coordinates (x East, y North, z Up), unit sphere:
  ``world/sphere`` (static grid: horizon, altitude circles, meridians), ``world/axes`` (E, N, U),
  ``world/stars`` (apparent catalog directions s_enu of the frame's identified stars),
  ``world/outliers`` (those down-weighted);
* ``world/vf`` — ``Transform3D(mat3x3=R_enu_vf)`` per frame: maps VF coordinates into ENU (rerun's
  convention: a transform maps its entity's space into its parent's);
* ``world/vf/<cam>`` — static ``Transform3D(mat3x3=R_vf_cam)``: maps camera-frame coordinates into VF;
* ``world/vf/<cam>/boresight`` — static arrow along the camera's +Z (its optical axis), in CF;
* ``world/vf/<cam>/stars`` — the measured directions of the frame's stars in CF (calibrated
  intrinsics), so through both transforms they land on ``world/stars``;
* with an IMU (results.json's ``imu``): ``world/vf/mf`` — static ``Transform3D(mat3x3=R_vf_mf)``: maps
  MF coordinates into VF, so through ``world/vf`` the IMU's attitude R_enu_mf = R_enu_vf · R_vf_mf;
  ``world/vf/mf/axes`` — static arrows along MF's x, y, z; ``attitude_mf/psi_deg``, ``theta_deg``,
  ``gamma_deg`` — ψ, ϑ, γ of R_enu_mf per calibrated frame, beside the stars' ``attitude/…``;
  ``gyro/e_over_sigma_x``, ``_y``, ``_z`` — each gyro increment's residual over its σ (MF axes,
  gyro_residuals.csv), at the time of the increment's second frame;
* ``info`` — static text: session, arrow scale, how to read the views.

A default blueprint is embedded: the cameras' images side by side; the 3-D sky, the per-frame RMS
and the attitude angles beside them (with an IMU also R_enu_mf's angles and the gyro residuals).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.estimation.detections import MISIDENTIFIED_DEG, DetectionTable, OutputError

RRD_FILE = "session.rrd"
APPLICATION_ID = "fgcal"
COLORS = {"detected": (200, 200, 200), "predicted": (60, 200, 80), "used": (230, 230, 230),
          "outlier": (255, 40, 40), "misidentified": (230, 60, 230), "excluded": (255, 160, 0),
          "star": (255, 230, 120)}


def _path(*parts: str) -> str:
    import rerun as rr  # deferred here and below: only the recording needs rerun, and it is slow to import

    return "/".join(rr.escape_entity_path_part(p) for p in parts)  # camera ids may hold any character


def default_arrow_scale(res: dict, table: DetectionTable) -> float:
    """Scale so that the 90th-percentile used residual spans 4 % of the widest sensor."""
    used = table.status == "used"
    if not used.any():
        return 1000.0
    width = max(c["width_px"] for c in res["cameras"])
    return float(0.04 * width / max(float(np.percentile(table.norm_px[used], 90)), 1e-6))


@dataclass
class RecordingSummary:
    """What :func:`record` logged, for callers (the tests check the .rrd read back against the session
    and residuals.csv instead, independently of this bookkeeping)."""

    path: Path
    arrow_scale: float
    frames: list = field(default_factory=list)  # frame numbers logged on the time lines
    counts: dict = field(default_factory=dict)  # entity path → total instances logged
    rows: dict = field(default_factory=dict)  # entity path → number of (time-stamped) log calls
    images: int = 0

    def add(self, entity: str, n: int):
        self.counts[entity] = self.counts.get(entity, 0) + int(n)
        self.rows[entity] = self.rows.get(entity, 0) + 1


def _utc_datetime64(canonical: str) -> np.datetime64:
    return np.datetime64(canonical.rstrip("Z").replace(" ", "T")[:29], "ns")


def _display_jpeg(image: np.ndarray):
    import rerun as rr

    lo, hi = np.percentile(image, [1.0, 99.9])
    img8 = np.clip((image.astype(float) - lo) / max(hi - lo, 1.0) * 255.0, 0, 255).astype(np.uint8)
    return rr.Image(img8).compress(jpeg_quality=85)


def _sphere_strips() -> list[np.ndarray]:
    t = np.linspace(0, 2 * np.pi, 121)
    strips = []
    for alt in np.radians([0, 30, 60]):  # horizon and altitude circles
        strips.append(np.stack([np.cos(alt) * np.cos(t), np.cos(alt) * np.sin(t), np.full_like(t, np.sin(alt))], 1))
    a = np.linspace(0, np.pi / 2, 31)
    for az in np.radians(np.arange(0, 360, 30)):  # meridians from the horizon to the zenith
        strips.append(np.stack([np.cos(a) * np.sin(az), np.cos(a) * np.cos(az), np.sin(a)], 1))
    return strips


def blueprint(camera_ids, imu: bool = False):
    import rerun.blueprint as rrb

    images = [rrb.Spatial2DView(origin=f"/{_path(c, 'image')}", name=f"{c} image") for c in camera_ids]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*images),
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/world", name="sky (ENU, unit sphere)"),
                rrb.Vertical(rrb.TimeSeriesView(origin="/rms", name="per-frame RMS (px)"),
                             rrb.TimeSeriesView(origin="/attitude", name="attitude R_enu_vf (deg)"),
                             *([rrb.TimeSeriesView(origin="/attitude_mf", name="IMU attitude R_enu_mf (deg)"),
                                rrb.TimeSeriesView(origin="/gyro", name="gyro residuals e/σ (MF)")] if imu else [])),
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame"),
        collapse_panels=False,
    )


def record(path, res: dict, table: DetectionTable, session=None, arrow_scale: float | None = None,
           say=None, gyro=None) -> RecordingSummary:
    """Write the recording to ``path`` (the caller makes it atomic: inspection.py); see the module docstring.
    ``gyro``: the gyro.GyroResiduals of a calibration with an IMU (its time series), else None.  rerun's
    file writer failing (a full disk: its RuntimeError) is an OutputPathError naming the path."""
    from factorgraph_cal.io.atomic import OutputPathError

    try:
        return _record(path, res, table, session, arrow_scale, say, gyro)
    except RuntimeError as exc:
        raise OutputPathError(f"{path}: the rerun recording could not be written ({' '.join(str(exc).split())[:200]}); "
                              "expected room for it on that file system") from None


def _record(path, res: dict, table: DetectionTable, session, arrow_scale, say, gyro) -> RecordingSummary:
    import rerun as rr

    say = say or (lambda m: None)
    path = Path(path)
    scale = default_arrow_scale(res, table) if arrow_scale is None else float(arrow_scale)
    summary = RecordingSummary(path, scale)
    cams = {c["id"]: c for c in res["cameras"]}
    camera_ids = list(session.camera_ids) if session is not None else list(cams)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"fgcal-{res['session']}", send_properties=False)
    rec.set_log_time_enabled(False)  # deterministic content: only our time lines
    rec.set_log_tick_enabled(False)
    im = res.get("imu")
    R_vf_mf = np.array(im["rotation_vf_mf"], dtype=float) if im else None
    rec.save(path, default_blueprint=blueprint(camera_ids, imu=bool(im)))

    def log(entity, archetype, n, static=False):
        rec.log(entity, archetype, static=static)
        summary.add(entity, n)

    # ---------------------------------------------------------------- static
    log("info", rr.TextDocument(
        f"# fgcal calibration of {res['session']}\n\n"
        f"Residual arrows (`<cam>/image/residuals`) are the ideal-plane residual m − q times **{scale:.4g}**, "
        "from the predicted to the measured position. Grey: used; red: down-weighted; magenta: misidentified "
        f"(the catalog star more than {MISIDENTIFIED_DEG:g}° off); orange: otherwise excluded.\n\n"
        "`world` is ENU (x East, y North, z Up); `world/vf` holds R_enu_vf (VF → ENU) per frame, "
        "`world/vf/<cam>` R_vf_cam (camera → VF)" + (", `world/vf/mf` R_vf_mf (IMU's MF → VF); `gyro/…` each "
        "gyro increment's residual over its σ" if im else "") + ".", media_type="text/markdown"), 1, static=True)
    if im:
        # R_vf_mf maps MF coordinates into VF (child → parent in rerun): world/vf/mf is the IMU's attitude
        log("world/vf/mf", rr.Transform3D(mat3x3=R_vf_mf), 1, static=True)
        log("world/vf/mf/axes", rr.Arrows3D(vectors=np.eye(3) * 0.5, labels=["MF x", "MF y", "MF z"],
                                            colors=[(255, 120, 120), (120, 255, 120), (120, 160, 255)]), 3,
            static=True)
    log("world/sphere", rr.LineStrips3D(_sphere_strips(), radii=0.002, colors=(90, 90, 110)), 1, static=True)
    log("world/axes", rr.Arrows3D(vectors=np.eye(3) * 1.1, colors=[(255, 0, 0), (0, 255, 0), (0, 80, 255)],
                                  labels=["E", "N", "U"]), 3, static=True)
    for cid in camera_ids:
        c = cams.get(cid)
        if c is None:
            continue
        W, H = c["width_px"], c["height_px"]
        log(_path(cid, "image", "sensor"), rr.Boxes2D(mins=[0, 0], sizes=[W, H], colors=(120, 120, 120)), 1,
            static=True)
        # R_vf_cam maps camera-frame coordinates into VF (child → parent in rerun)
        log(_path("world", "vf", cid), rr.Transform3D(mat3x3=np.array(c["rotation"])), 1, static=True)
        log(_path("world", "vf", cid, "boresight"), rr.Arrows3D(vectors=[[0, 0, 1]], labels=[cid],
                                                                  colors=(80, 160, 255)), 1, static=True)

    # ---------------------------------------------------------------- per frame
    frames_res = {f["frame"]: np.array(f["rotation"]) for f in res["frames"]}
    if session is not None:
        frame_numbers = [int(f) for f in session.frames.frame.tolist()]
        frame_time = dict(zip(frame_numbers, session.frames.time_utc))
        det = session.detections
    else:
        frame_numbers = sorted(set(table.frame.tolist()) | set(frames_res))
        frame_time = dict(zip(table.frame.tolist(), table.time_utc.tolist()))
        det = None
    rows_of_frame: dict = {}
    for k, f in enumerate(table.frame.tolist()):
        rows_of_frame.setdefault(f, []).append(k)
    det_of_frame: dict = {}
    if det is not None:
        for k, f in enumerate(det.frame.tolist()):
            det_of_frame.setdefault(f, []).append(k)
    intr = {cid: cm.Intrinsics(c["focal_length_mm"], *c["principal_point_px"], *c["radial_distortion"],
                               c["pixel_size_um"] * 1e-3) for cid, c in cams.items()}
    gyro_of_frame = {} if gyro is None else {int(f): k for k, f in enumerate(gyro.frame_b.tolist())}
    n_frames = len(frame_numbers)
    for j, f in enumerate(frame_numbers):
        if f not in frame_time:
            continue
        if j % 25 == 0:
            say(f"rerun: frame {j + 1} of {n_frames}")
        rec.set_time("frame", sequence=f)
        rec.set_time("utc", timestamp=_utc_datetime64(frame_time[f]))
        summary.frames.append(f)
        ks = np.array(rows_of_frame.get(f, []), dtype=int)
        t = table.select(ks) if len(ks) else table.select(np.zeros(0, dtype=int))
        if f in frames_res:
            R_enu_vf = frames_res[f]
            # R_enu_vf maps VF coordinates into ENU (child → parent in rerun)
            log("world/vf", rr.Transform3D(mat3x3=R_enu_vf), 1)
            ypr = rotations.ypr_deg_from_matrix(R_enu_vf)
            for name, v in zip(("psi_deg", "theta_deg", "gamma_deg"), ypr):
                log(f"attitude/{name}", rr.Scalars(float(v)), 1)
            if R_vf_mf is not None:  # the IMU's attitude R_enu_mf = R_enu_vf · R_vf_mf
                ypr_mf = rotations.ypr_deg_from_matrix(R_enu_vf @ R_vf_mf)
                for name, v in zip(("psi_deg", "theta_deg", "gamma_deg"), ypr_mf):
                    log(f"attitude_mf/{name}", rr.Scalars(float(v)), 1)
        if f in gyro_of_frame:  # the increment ending at this frame
            z = gyro.normalized[gyro_of_frame[f]]
            for a, v in zip("xyz", z):
                log(f"gyro/e_over_sigma_{a}", rr.Scalars(float(v)), 1)
        if len(t):
            log("world/stars", rr.Points3D(t.s_enu, radii=0.003, colors=COLORS["star"]), len(t))
            out = t.status == "outlier"
            if out.any():
                log("world/outliers", rr.Points3D(t.s_enu[out], radii=0.006, colors=COLORS["outlier"],
                                                  labels=t.star_id[out].tolist()), int(out.sum()))
        for cid in camera_ids:
            img_path = session.image_path(cid, f) if session is not None else None
            if img_path is not None:  # read as detection reads it (colour averaged to mono)
                from factorgraph_cal.images.detect import read_frame  # deferred: it imports cv2

                sc = session.camera(cid)
                log(_path(cid, "image"), _display_jpeg(read_frame(img_path, (sc.width_px, sc.height_px))[0]), 1)
                summary.images += 1
            if det is not None:
                dk = [k for k in det_of_frame.get(f, []) if det.camera[k] == cid]
                if dk:
                    xy = np.stack([det.x_px[dk], det.y_px[dk]], 1) + 0.5
                    log(_path(cid, "image", "detected"), rr.Points2D(xy, radii=3.0, colors=COLORS["detected"]),
                        len(dk))
            m = t.camera == cid
            has = m & np.isfinite(t.ex_px)
            if det is None and m.any():  # no session: the identified detections are what we have
                log(_path(cid, "image", "detected"), rr.Points2D(np.stack([t.x_px[m], t.y_px[m]], 1) + 0.5,
                                                                 radii=3.0, colors=COLORS["detected"]), int(m.sum()))
            out = m & (t.status == "outlier")  # at the measured centroid: a misidentified star may have no
            if out.any():                      # residual at all (its catalog direction behind the camera)
                log(_path(cid, "image", "outliers"), rr.Points2D(
                    np.stack([t.x_px[out], t.y_px[out]], 1) + 0.5, radii=8.0, colors=COLORS["outlier"],
                    labels=t.star_id[out].tolist()), int(out.sum()))
            mis = m & (t.status == "misidentified")
            if mis.any():
                log(_path(cid, "image", "misidentified"), rr.Points2D(
                    np.stack([t.x_px[mis], t.y_px[mis]], 1) + 0.5, radii=8.0, colors=COLORS["misidentified"],
                    labels=t.star_id[mis].tolist()), int(mis.sum()))
            if has.any():
                pred = np.stack([t.x_pred_px[has], t.y_pred_px[has]], 1) + 0.5
                log(_path(cid, "image", "predicted"), rr.Points2D(pred, radii=2.0, colors=COLORS["predicted"]),
                    int(has.sum()))
                st = t.status[has]
                colors = np.array([COLORS[s] if s in ("used", "outlier", "misidentified") else COLORS["excluded"]
                                   for s in st], dtype=np.uint8)
                vec = np.stack([t.ex_px[has], t.ey_px[has]], 1) * scale
                log(_path(cid, "image", "residuals"), rr.Arrows2D(origins=pred, vectors=vec, colors=colors,
                                                                  radii=1.0), int(has.sum()))
                used = has & (t.status == "used")
                if used.any():
                    log(_path("rms", cid), rr.Scalars(float(np.sqrt(np.mean((t.ex_px[used] ** 2 +
                                                                              t.ey_px[used] ** 2) / 2)))), 1)
                if cid in intr:
                    e_cam = cm.raster_to_direction(t.x_px[has], t.y_px[has], intr[cid])
                    log(_path("world", "vf", cid, "stars"), rr.Points3D(e_cam, radii=0.003,
                                                                        colors=COLORS["predicted"]),
                        int(has.sum()))
    rec.flush()
    rec.disconnect()
    return summary


# ============================================================================ viewing


def has_display() -> bool:
    """A native viewer can open a window: macOS, Windows, or an X11/Wayland display."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_command() -> list[str]:
    """The rerun CLI of this environment (the ``rerun`` script beside this Python, else ``python -m rerun``)."""
    exe = Path(sys.executable).with_name("rerun")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def serve_ports(web_port: int | None) -> tuple[int, int]:
    """The web viewer's port and the gRPC port its page reads the recording from: ``--port P`` fixes both,
    P and P + 1 (one pair to forward through an SSH tunnel); without it, two free ones."""
    if web_port is None:
        return _free_port(), _free_port()
    return int(web_port), int(web_port) + 1


def serve_command(rrd, web_port: int, grpc_port: int) -> tuple[list[str], str]:
    """The command that serves ``rrd`` to a web viewer on localhost, and the address to open."""
    cmd = rerun_command() + ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                             "--port", str(grpc_port), str(rrd)]
    url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy")
    return cmd, url


def resolve_rrd(target) -> Path:
    """``fgcal view`` accepts an output directory (its session.rrd) or an .rrd file."""
    p = Path(target)
    rrd = p / RRD_FILE if p.is_dir() else p
    if not rrd.is_file():
        if p.is_dir():
            raise FileNotFoundError(f"{rrd}: not found; record one with fgcal calibrate SESSION -o {p} "
                                    f"--rrd {rrd}")
        raise FileNotFoundError(f"{p}: not found; expected an output directory of fgcal calibrate or an .rrd file")
    with rrd.open("rb") as fh:
        magic = fh.read(4)
    if magic not in (b"RRF2", b"RRF1", b"RRIS"):
        raise OutputError(f"{rrd}: not a rerun recording (starts with {magic!r}); expected an .rrd written by "
                         "fgcal calibrate --rrd")
    return rrd


def view(target, web: bool = False, web_port: int | None = None, out=print) -> int:
    """Open the recording: a native viewer where a display exists (and ``web`` is not asked), else
    serve it on localhost and print the address; blocks until the viewer or the server ends."""
    rrd = resolve_rrd(target)
    if has_display() and not web:
        out(f"opening {rrd} in the rerun viewer")
        return subprocess.call(rerun_command() + [str(rrd)])
    web, grpc = serve_ports(web_port)
    cmd, url = serve_command(rrd, web, grpc)
    out(f"serving {rrd} on localhost (no display); open {url}  (Ctrl-C to stop)")
    out(f"from another machine: ssh -L {web}:127.0.0.1:{web} -L {grpc}:127.0.0.1:{grpc} THIS_HOST, then open the "
        "same address there (the viewer's page and its data: both ports)")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        return 0
