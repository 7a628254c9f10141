"""Shared test helpers: a small valid session built in code, and paths."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np

from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.session import (Camera, Detections, EarthOrientation,
                                        Frames, Imu, ImuConfig,
                                        NominalOrientation, Session, Site,
                                        StarTable, Truth, TruthCamera,
                                        TruthFrame, Weather, read_session)
from factorgraph_cal.simulation import simulate as sim

TESTS = Path(__file__).resolve().parent
DATA = TESTS / "data"
VALID_SESSION = DATA / "valid_session"
INVALID_CORPUS = DATA / "invalid_sessions"
REPO = TESTS.parent
SAMPLE_SESSION = REPO / "data" / "sample-session"
SAMPLE_IMAGES = REPO / "data" / "sample-images"
SHARED = REPO.parent / "shared"


def tree(root) -> dict:
    """Relative path → SHA-256 (files), 'dir' (directories), '-> target' (links) of everything under root."""
    import hashlib
    import os

    out = {}
    for dp, dns, fns in os.walk(root):
        for n in dns + fns:
            p = Path(dp, n)
            rel = p.relative_to(root).as_posix()
            out[rel] = ("-> " + os.readlink(p) if p.is_symlink() else "dir" if p.is_dir()
                        else hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def same_tree(a, b) -> bool:
    """Two directory trees with the same files, byte for byte (fgcal's output manifest aside: it names
    the software version that wrote the files)."""
    stack = [filecmp.dircmp(a, b, ignore=[".fgcal-output.json"])]
    while stack:
        d = stack.pop()
        if d.left_only or d.right_only:
            return False
        _, mismatch, errors = filecmp.cmpfiles(d.left, d.right, d.common_files, shallow=False)
        if mismatch or errors:
            return False
        stack.extend(d.subdirs.values())
    return True


# A regenerated sample may differ from the committed one in the last printed digit: numpy's SIMD kernels
# (with or without AVX-512) sum in other orders, ~1 ulp (2e-16 relative) amplified by a few operations.
# 1e-12 relative is four orders above that and six below anything physical (1e-6 px of a 2048-px raster).
SAME_REL = 1e-12


def _same_number(a: str, b: str) -> bool:
    try:
        x, y = float(a), float(b)
    except ValueError:
        return a == b
    return x == y or abs(x - y) <= SAME_REL * max(abs(x), abs(y))


def _same_toml(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_toml(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_toml(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and _same_number(str(a), str(b))
    return a == b


def same_session(a, b) -> str | None:
    """Why two session directories differ (None if they are the same session): the same files; CSV cells
    and TOML values equal, numbers within SAME_REL; FITS pixels within 1 ADU (a value at .5 ADU before
    rounding may round either way); other files byte for byte. The writer's manifest is left out."""
    import csv
    import tomllib

    a, b = Path(a), Path(b)
    files = lambda r: sorted(p.relative_to(r).as_posix() for p in r.rglob("*")
                             if p.is_file() and p.name != ".fgcal-output.json")
    if files(a) != files(b):
        return f"other files: {sorted(set(files(a)) ^ set(files(b)))}"
    for rel in files(a):
        x, y = a / rel, b / rel
        if rel.endswith(".csv"):
            rx, ry = (list(csv.reader(open(f, newline="", encoding="utf-8"))) for f in (x, y))
            if len(rx) != len(ry) or rx[:1] != ry[:1]:
                return f"{rel}: other header or row count"
            for k, (u, v) in enumerate(zip(rx, ry)):
                if len(u) != len(v) or not all(_same_number(c, d) for c, d in zip(u, v)):
                    return f"{rel} line {k + 1}: {u} vs {v}"
        elif rel.endswith(".toml"):
            if not _same_toml(tomllib.loads(x.read_text("utf-8")), tomllib.loads(y.read_text("utf-8"))):
                return f"{rel}: other values"
        elif rel.endswith(".fits"):
            from astropy.io import fits

            dx, dy = fits.getdata(x).astype(np.int64), fits.getdata(y).astype(np.int64)
            if dx.shape != dy.shape or np.abs(dx - dy).max() > 1:
                return f"{rel}: pixels differ by more than 1 ADU"
        elif x.read_bytes() != y.read_bytes():
            return f"{rel}: other bytes"
    return None


def make_camera(cid: str, form: str, values, **kw) -> Camera:
    base = dict(width_px=2048, height_px=2048, pixel_size_um=6.9, focal_length_mm=106.0,
                focal_length_sigma_mm=0.05, principal_point_px=(1023.5, 1023.5),
                principal_point_sigma_px=(1.0, 1.0), radial_distortion=(0.0, 0.0),
                radial_distortion_sigma=(0.05, 5.0), nominal_sigma_deg=1.0)
    base.update(kw)
    return Camera(cid, nominal=NominalOrientation(form, values), **base)


def make_small_session() -> Session:
    """3 cameras (one nominal orientation in each form), 4 frames, every optional table."""
    R3 = rotations.matrix_from_ypr_deg([-30.0, 5.0, 20.0])
    q2 = tuple(float(v) for v in rotations.quaternion_wxyz_from_matrix(rotations.matrix_from_ypr_deg([40.0, 0.0, -20.0])))
    cams = (
        make_camera("cam1", "ypr_deg", (0.0, 0.0, 0.0), reference=True, centroid_sigma_px=0.1),
        make_camera("cam2", "quaternion_wxyz", q2, principal_point_px=(1020.25, 1030.75), radial_distortion=(1e-3, 0.0)),
        make_camera("cam_3", "rotation", tuple(tuple(float(v) for v in r) for r in R3)),
    )
    frames = Frames(
        frame=[0, 1, 2, 10],
        time_utc=("2023-10-03T20:15:07.25Z", "2023-10-03T20:15:08.25Z", "2023-10-03T20:15:09.25Z",
                  "2023-10-03T20:20:00Z"),
        exposure_s=[0.2, 0.2, 0.2, 0.2],
        position=[0, 0, 0, 1],
    )
    star_ids = ["HIP 32349", "HIP 30438", "", "HIP 27989", "MY-STAR-1", "HIP 24436"]
    rows = []
    for f in (0, 1, 2, 10):
        for j, cam in enumerate(("cam1", "cam2", "cam_3")):
            for k in range(2):
                sid = star_ids[(j * 2 + k + f) % len(star_ids)]
                rows.append((f, cam, 100.5 + 300 * k + 10 * j + f, 1800.25 - 250 * k - 7 * j, 1000.0 * (k + 1), sid))
    det = Detections(
        frame=[r[0] for r in rows], camera=[r[1] for r in rows], x_px=[r[2] for r in rows],
        y_px=[r[3] for r in rows], flux=[r[4] for r in rows], star_id=[r[5] for r in rows],
    )
    stars = StarTable(
        star_id=("HIP 32349", "MY-STAR-1"), ra_deg=[101.28715533, 10.5], dec_deg=[-16.71611586, 45.25],
        pmra_mas_per_yr=[-546.01, 1.5], pmdec_mas_per_yr=[-1223.07, -2.25], parallax_mas=[379.21, 0.0],
        epoch_jyear=[1991.25, 2016.0], mag=[-1.46, 9.5], radial_velocity_km_s=[-5.5, 0.0],
    )
    imu = Imu(  # three samples spanning the frames (a session with imu.csv has [imu] too)
        time_utc=("2023-10-03T20:15:07Z", "2023-10-03T20:17:37Z", "2023-10-03T20:20:07Z"),
        gyro_rad_s=[[1e-5, -2e-5, 7.29e-5]] * 3, acc_m_s2=[[0.01, -0.02, 9.81]] * 3,
        config=ImuConfig(1 / 150, NominalOrientation("ypr_deg", (0.0, 0.0, 0.0)), 1.0, 5.8e-7, 4.8e-8),
    )
    truth = Truth(
        cameras=tuple(TruthCamera(c.id, tuple(tuple(float(v) for v in r) for r in c.R_vf_cam_nominal),
                                  c.focal_length_mm + 0.01, (1024.0, 1023.0), (1e-3, 0.0)) for c in cams),
        frames=(TruthFrame(0, tuple(tuple(float(v) for v in r) for r in np.eye(3))),),
    )
    return Session(
        name="small-test-session",
        site=Site(55.75, 37.62, 180.0),
        cameras=cams,
        frames=frames,
        weather=Weather(995.0, 4.0, 0.7, 0.65),
        earth_orientation=EarthOrientation(0.0115, 0.3, 0.329),
        detections=det,
        stars=stars,
        imu=imu,
        truth=truth,
    )


def paper_problem(duration_s: float = 60.0, seed: int = 5):
    """The calibration problem of the paper preset with short positions (60 s: ≈ 18 frames, 3 cameras,
    ≈ 1000 stars, 0.5 % wrong ids), for the estimator's tests."""
    from factorgraph_cal.estimation import calibrate as cal
    from factorgraph_cal.simulation import simulate as sim
    from factorgraph_cal.sky import astrometry as am

    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = duration_s
    s = sim.simulate(cfg, seed=seed).session
    pb, _ = cal.build_problem(s, am.session_star_directions(s, "full", None))
    return pb


def study_within_its_prediction(session_dir, tmp_path, bound: float = 0.25) -> dict:
    """Calibrate ``session_dir`` and run the study (the commands, as a user would); every configuration's
    σ_X at R = 5, 10, 17 within ``bound`` of its prediction (the issues' 25 %). Returns σ_X (″) by
    (configuration, R)."""
    import csv

    from factorgraph_cal.cli.main import main

    out = Path(tmp_path) / "cal"
    assert main(["calibrate", str(session_dir), "-o", str(out), "--no-report", "--quiet"]) == 0
    assert main(["study", str(session_dir), "--calibration", str(out / "results.json"), "--quiet"]) == 0
    with open(out / "study" / "study.csv", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    checked = 0
    for r in rows:
        if int(r["R"]) in (5, 10, 17):
            ratio = float(r["sigma_arcsec"]) / float(r["predicted_sigma_arcsec"])
            assert 1 - bound <= ratio <= 1 + bound, (r["configuration"], r["R"], ratio)
            checked += 1
    assert checked == 7 * 3
    return {(r["configuration"], int(r["R"])): float(r["sigma_arcsec"]) for r in rows}


def imu_session(tmp_path, preset: str, seconds: float, seed: int = 2) -> Session:
    """A simulated night of an IMU preset (paper-imu, paper-imu-static) with every position ``seconds``
    long (a minute or two keeps a test short), written under ``tmp_path`` and read back."""
    cfg = sim.load_config(preset)
    for p in cfg["position"]:
        p["duration_s"] = seconds
    return read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), Path(tmp_path) / preset))
