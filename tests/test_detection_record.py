"""Issue 17, item 3: one record per detection. The calibration builds the detection record once
(Calibration.detections, written as residuals.csv); the report, the recording and the virtual camera
read it; the astrometry runs once per calibration. On the sample session its statuses are checked
against the simulator's truth (truth.toml's wrong identifications)."""

import csv
import dataclasses
import shutil
import tomllib

import numpy as np

from factorgraph_cal.estimation import rig
from factorgraph_cal.geometry.rotations import exp_so3
import pytest

import helpers
from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.cli import main
from factorgraph_cal.estimation import calibrate as calmod
from factorgraph_cal.estimation import factors
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.inspection import report
from factorgraph_cal.estimation import detections as rs
from factorgraph_cal.io.session import SessionWarning, duplicate_id_mask, read_session
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.sky import astrometry as am

# Residuals of the record against a fresh star_residuals evaluation. The fit's come from the fast
# path's batched evaluation of the same equation at the same solution, in another order of operations:
# float64 rounding (2.2e-16) times the ideal-plane scale f ≈ 1.5e4 px and a few operations, ≈ 1e-11 px
# for a true star. 1e-9 px leaves a margin of 100 and is 7 orders below the 0.03 px centroid noise.
# A misidentified star's catalog direction may lie near the camera's image plane (o_z → 0), where
# q = f·o_xy/o_z amplifies the same rounding: there 1e-14 relative (measured 6e-15 on the sample,
# |e| up to 9e5 px).
RESIDUAL_ATOL_PX = 1e-9
RESIDUAL_RTOL = 1e-14


def wrong_ids(session_dir) -> set:
    truth = tomllib.loads((session_dir / "truth.toml").read_text(encoding="utf-8"))
    return {(int(f), c, s) for f, c, s in truth["wrong_identifications"]}


def keys(t, mask=None) -> set:
    m = np.ones(len(t), bool) if mask is None else mask
    return {(int(f), str(c), str(s)) for f, c, s in zip(t.frame[m], t.camera[m], t.star_id[m])}


class CountingAstrometry:
    """am.session_star_directions, counting its calls (patched as the module attribute every stage uses)."""

    def __init__(self, mp):
        self.calls, self._real = 0, am.session_star_directions
        mp.setattr(am, "session_star_directions", self)

    def __call__(self, *a, **k):
        self.calls += 1
        return self._real(*a, **k)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """fgcal calibrate, report and attitude on the sample session, with the astrometry's calls counted."""
    out = tmp_path_factory.mktemp("record") / "cal"
    with pytest.MonkeyPatch.context() as mp:
        count = CountingAstrometry(mp)
        assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet"]) == 0
        after_calibrate = count.calls
        assert main(["report", str(out), "--quiet"]) == 0
        assert main(["attitude", str(helpers.SAMPLE_SESSION), "--calibration", str(out / "results.json"),
                     "-o", str(out / "attitude.csv")]) == 0
        return out, after_calibrate, count.calls


@pytest.fixture(scope="module")
def sample():
    session = read_session(helpers.SAMPLE_SESSION)
    return session, calmod.calibrate(session, calmod.Options())


def test_the_astrometry_runs_once_per_calibrate_report_attitude(pipeline):
    out, after_calibrate, total = pipeline
    assert after_calibrate == 1 and total == 1
    assert (out / "attitude.csv").is_file() and (out / "report.html").is_file()


def test_residuals_csv_is_the_calibrations_record(pipeline, sample):
    """What fgcal calibrate wrote is Calibration.detections, read back to the last bit (CSV floats are
    written with repr), and residual_table hands out that record, not a recomputation."""
    out, _, _ = pipeline
    session, cal = sample
    assert rs.residual_table(session, cal) is cal.detections
    written = rs.read_residuals(out / "residuals.csv")
    assert len(written) == len(cal.detections) == int(session.detections.identified.sum())
    for c in rs.COLUMNS:
        a, b = getattr(written, c), getattr(cal.detections, c)
        assert np.array_equal(a, b, equal_nan=True) if a.dtype.kind == "f" else np.array_equal(a, b), c


def _fresh_residuals(session, cal, t):
    """star_residuals at the calibrated solution for every row of a calibrated (frame, camera); NaN elsewhere."""
    cams = {c.id: (i, c) for i, c in enumerate(cal.cameras)}
    frames = {f: (n, R) for n, (f, R, _) in enumerate(cal.frames)}
    e = np.full((len(t), 2), np.nan)
    for f, cid in set(zip(t.frame.tolist(), t.camera.tolist())):
        if cid not in cams or f not in frames:
            continue
        ks = np.flatnonzero((t.frame == f) & (t.camera == cid))
        (i, c), (n, R_enu_vf) = cams[cid], frames[f]
        key = gr.T(n * len(cal.cameras) + i)
        t_rad = cal.values.atVector(key) if cal.values.exists(key) else None
        s_enu = t.s_enu[ks]
        if c.rig is not None:  # the camera's clock offset: its stars where the sky puts them at t + δ (rig.py)
            s_enu = s_enu @ exp_so3(c.rig["values"][4] * rig.sky_rate_enu(session.site.latitude_deg)).T
        block = factors.StarBlock(t.x_px[ks], t.y_px[ks], s_enu, np.ones(len(ks)), c.pixel_size_mm)
        e[ks] = factors.star_residuals(block, R_enu_vf, c.R_vf_cam, c.intrinsics, t_rad)[0]
    return e


@pytest.mark.parametrize("mode", ["joint", "sequential"])
def test_record_residuals_are_the_measurement_equation(sample, mode):
    """Every residual of the record — the fit's own for its stars, star_residuals for the others in a
    calibrated (frame, camera) — equals a fresh star_residuals evaluation at the calibrated solution
    (tolerances above); the catalog directions are those of a fresh astrometry run, bit for bit."""
    session, cal = sample
    if mode == "sequential":
        with pytest.warns(calmod.CalibrationWarning, match="sequential"):
            cal = calmod.calibrate(session, calmod.Options(mode="sequential"))
    t = cal.detections
    e_rec = np.stack([t.ex_px, t.ey_px], axis=1)
    e_new = _fresh_residuals(session, cal, t)
    assert np.array_equal(np.isnan(e_rec), np.isnan(e_new))
    ok = np.isfinite(e_new)
    np.testing.assert_allclose(e_rec[ok], e_new[ok], rtol=RESIDUAL_RTOL, atol=RESIDUAL_ATOL_PX)
    in_fit = np.isfinite(t.weight)
    assert in_fit.sum() == cal.n_observations and np.isfinite(e_rec[in_fit & (t.status != "misidentified")]).all()
    assert not ok[np.isin(t.status, ["frame_excluded", "camera_excluded"])].any()
    d = am.session_star_directions(session, cal.options.model, cal.zenith_limit_deg)
    order = np.lexsort((session.detections.star_id[d.detection_index], session.detections.camera[d.detection_index],
                        session.detections.frame[d.detection_index]))
    assert np.array_equal(t.s_enu, d.s_enu[order]) and np.array_equal(t.zenith_deg, d.zenith_deg[order])
    # the predicted positions: within 1 px of the measured centroid for the used stars (residuals ~0.1 px)
    used = t.status == "used"
    assert np.max(np.hypot(t.x_px[used] - t.x_pred_px[used], t.y_px[used] - t.y_pred_px[used])) < 1.0


def test_statuses_on_the_sample_against_the_truth(sample):
    """The sample's 40 wrong ids (truth.toml) are exactly the rows called misidentified: the 25 the
    calibration excluded as beyond the zenith limit (their catalog stars lie anywhere on the sky) and
    the 15 the robust loss gave weight 0. Nothing is left 'beyond_zenith'; the few outliers (2 with the
    noise by brightness, 4 with one noise level) are true stars, slightly down-weighted; every misidentified star lies ≥ 5° from its detection, every other within 10″."""
    session, cal = sample
    t = cal.detections
    wrong = wrong_ids(helpers.SAMPLE_SESSION)
    mis = t.status == "misidentified"
    assert keys(t, mis) == wrong and len(wrong) == 40
    beyond = {tuple(k) for k in cal.exclusions.beyond_zenith}
    assert len(beyond) == 25 and beyond <= wrong and not np.any(t.status == "beyond_zenith")
    assert np.all(np.isnan(t.weight[mis & (t.zenith_deg > cal.zenith_limit_deg)]))
    assert np.sum(mis & np.isfinite(t.weight)) == 15 and np.all(t.weight[mis & np.isfinite(t.weight)] == 0.0)
    out = t.status == "outlier"
    assert 1 <= out.sum() <= 4 and not keys(t, out) & wrong and np.all((t.weight[out] > 0) & (t.weight[out] < 1))
    assert t.counts() == {"used": len(t) - 40 - int(out.sum()), "outlier": int(out.sum()), "misidentified": 40}
    assert np.all(t.norm_px[out] < 1.0)  # px: the true stars the robust loss down-weighted lie just beyond it


def test_a_lower_zenith_limit_keeps_true_stars_beyond_it_apart(sample):
    """With the zenith limit at 30° (the sample's true stars lie at 17–35°), the true stars beyond it
    are 'beyond_zenith' (with a residual of their own, well within the 1° rule), while the wrong ids are
    still exactly the misidentified rows."""
    session, _ = sample
    cal = calmod.calibrate(session, calmod.Options(zenith_limit_deg=30.0))
    t = cal.detections
    wrong = wrong_ids(helpers.SAMPLE_SESSION)
    beyond = t.status == "beyond_zenith"
    assert beyond.sum() > 100 and not keys(t, beyond) & wrong
    assert np.all(t.zenith_deg[beyond] > 30.0) and np.all(np.isnan(t.weight[beyond]))
    assert keys(t, t.status == "misidentified") == wrong
    fin = beyond & np.isfinite(t.ex_px)
    assert fin.sum() >= 0.9 * beyond.sum() and np.median(t.norm_px[fin]) < 1.0  # px


def test_duplicate_ids_and_near_misses(tmp_path):
    """Near-miss misidentifications (the id of the nearest other star detected in the same frame and
    camera): both of such a pair are out of the fit; the one whose catalog star is far off is
    'misidentified', the other 'duplicate_id', and every misidentified row is one of the truth's wrong ids."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    cfg["noise"]["wrong_id_fraction"] = 0.05
    cfg["noise"]["wrong_id_near_fraction"] = 0.5
    s_dir = sim.write_simulation(sim.simulate(cfg, seed=7), tmp_path / "s")
    with pytest.warns(SessionWarning, match="appear twice in one"):
        session = read_session(s_dir)
    t = calmod.calibrate(session, calmod.Options()).detections
    dup = duplicate_id_mask(t.frame, t.camera, t.star_id, t.zenith_deg <= 70.0)
    assert dup.sum() >= 4
    assert set(t.status[dup]) <= {"duplicate_id", "misidentified"} and np.all(np.isnan(t.weight[dup]))
    assert np.any(t.status[dup] == "duplicate_id")
    assert keys(t, t.status == "misidentified") <= wrong_ids(s_dir)


def test_old_residuals_csv_is_still_read(pipeline, tmp_path):
    """A residuals.csv of the version before the record (no weight, sigma_px; the wrong ids called
    beyond_zenith or outlier) is read with NaN weights, and the report is built from it."""
    out, _, _ = pipeline
    old = shutil.copytree(out, tmp_path / "old")
    rows = list(csv.DictReader((out / "residuals.csv").open(encoding="utf-8")))
    n_out = sum(r["status"] == "outlier" for r in rows)  # the true stars the robust loss down-weighted
    with (old / "residuals.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, rs.OLD_COLUMNS, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            if r["status"] == "misidentified":
                r["status"] = "outlier" if r["weight"] else "beyond_zenith"
            w.writerow(r)
    t = rs.read_residuals(old / "residuals.csv")
    assert len(t) == len(rows) and np.all(np.isnan(t.weight)) and np.all(np.isnan(t.sigma_px))
    n_used = len(rows) - 40 - n_out
    assert t.counts() == {"used": n_used, "outlier": n_out + 15, "beyond_zenith": 25}
    res, table = report.load_output(old)  # (fgcal report itself refuses a residuals.csv changed since written)
    html = report.build_html(res, table, old)
    assert "Misidentified stars" not in html and f"{n_used} used, {n_out + 15} outlier, 25 beyond zenith" in html
    assert "Misidentified stars (40)" in (out / "report.html").read_text(encoding="utf-8")


def _same_stars(a: dict, b: dict, frames=None):
    frames = sorted(a) if frames is None else frames
    for f in frames:
        x, y = a[f], b[f]
        assert x.camera.tolist() == y.camera.tolist(), f
        for name in ("x_px", "y_px", "s_enu", "brightness"):
            assert np.array_equal(getattr(x, name), getattr(y, name)), (f, name)


def test_the_virtual_camera_reads_the_record_on_the_calibrated_session(pipeline, monkeypatch):
    """frame_stars on the calibrated session takes the record's used stars without any astrometry, and
    they are exactly those a fresh astrometry with the calibration's rules gives (the directions
    bit for bit, the same order); no misidentified, duplicate or beyond-zenith star among them."""
    out, _, _ = pipeline
    session = read_session(helpers.SAMPLE_SESSION)
    vc = vcm.VirtualCamera.from_results(out / "results.json", session)
    assert vc.detections is not None
    count = CountingAstrometry(monkeypatch)
    from_record = vcm.frame_stars(session, vc)
    assert count.calls == 0
    recomputed = vcm.frame_stars(session, dataclasses.replace(vc, detections=None))
    assert count.calls == 1
    n_used = int(np.sum(vc.detections.status == "used"))
    assert sorted(from_record) == sorted(recomputed) and sum(len(s.x_px) for s in from_record.values()) == n_used
    assert n_used >= 7912 - 40 - 4  # the sample's identified stars less its 40 wrong ids and a few outliers
    _same_stars(from_record, recomputed)
    t = vc.detections
    for f, s in from_record.items():  # each frame's stars are its used rows, no other
        used = (t.frame == f) & (t.status == "used")
        assert sorted(zip(s.camera.tolist(), s.x_px.tolist(), s.y_px.tolist())) == sorted(
            zip(t.camera[used].tolist(), t.x_px[used].tolist(), t.y_px[used].tolist()))


def test_another_session_is_computed_once_with_the_same_rules(pipeline, tmp_path, monkeypatch):
    """The sample with its first 20 frames' detections dropped is not the calibrated session (the record
    does not match it): frame_stars runs the astrometry once and gives, for the frames left, the stars
    the record gives on the calibrated session; fgcal attitude and fgcal study work on it."""
    out, _, _ = pipeline
    trimmed = shutil.copytree(helpers.SAMPLE_SESSION, tmp_path / "trimmed")
    lines = (trimmed / "detections.csv").read_text(encoding="utf-8").splitlines()
    frame_col = lines[0].split(",").index("frame")
    kept = [x for x in lines[1:] if int(x.split(",")[frame_col]) >= 20]
    (trimmed / "detections.csv").write_text("\n".join([lines[0]] + kept) + "\n", encoding="utf-8")
    full, part = read_session(helpers.SAMPLE_SESSION), read_session(trimmed)
    assert part.name == full.name
    vc = vcm.VirtualCamera.from_results(out / "results.json", part)
    assert rs.session_rows(vc.detections, part) is None  # the record is not this session's
    count = CountingAstrometry(monkeypatch)
    stars = vcm.frame_stars(part, vc)
    assert count.calls == 1 and min(stars) == 20
    _same_stars(stars, vcm.frame_stars(full, vc), frames=sorted(stars))
    assert count.calls == 1  # the calibrated session: from the record
    assert main(["attitude", str(trimmed), "--calibration", str(out / "results.json"),
                 "-o", str(tmp_path / "a.csv")]) == 0
    assert count.calls == 2
    rows = list(csv.DictReader((tmp_path / "a.csv").open(encoding="utf-8")))
    assert [int(r["frame"]) for r in rows] == sorted(stars)


def test_the_study_on_the_calibrated_session_reads_the_record(pipeline, tmp_path, monkeypatch):
    out, _, _ = pipeline
    count = CountingAstrometry(monkeypatch)
    assert main(["study", str(helpers.SAMPLE_SESSION), "--calibration", str(out / "results.json"),
                 "-o", str(tmp_path / "study"), "--quiet"]) == 0
    assert count.calls == 0 and (tmp_path / "study" / "study.csv").is_file()


def test_misidentified_rule_is_the_angle_to_the_catalog_star(sample):
    """The rule of the docstring, recomputed: in a calibrated (frame, camera), the angle between the
    measured direction (calibrated intrinsics) and the catalog star through R_enu_vf, R_vf_cam and the
    image motion exceeds MISIDENTIFIED_DEG exactly for the misidentified rows."""
    session, cal = sample
    t = cal.detections
    cams = {c.id: c for c in cal.cameras}
    frames = {f: (n, R) for n, (f, R, _) in enumerate(cal.frames)}
    miss = np.full(len(t), np.nan)
    for k in range(len(t)):
        c = cams[str(t.camera[k])]
        n, R = frames[int(t.frame[k])]
        key = gr.T(n * len(cal.cameras) + list(cams).index(c.id))
        o = t.s_enu[k] @ R @ c.R_vf_cam
        if cal.values.exists(key):
            tx, ty = cal.values.atVector(key)
            o = o + np.cross([tx, ty, 0.0], o)
        e = cm.raster_to_direction(t.x_px[k:k + 1], t.y_px[k:k + 1], c.camera_model)[0]
        miss[k] = np.degrees(np.arctan2(np.linalg.norm(np.cross(e, o)), e @ o))
    mis = t.status == "misidentified"
    assert np.array_equal(mis, miss > rs.MISIDENTIFIED_DEG)
    assert miss[mis].min() > 5.0 and miss[~mis].max() * 3600 < 10.0  # ° and ″: the gap the rule sits in


def test_the_record_knows_its_session_rows(sample):
    """The record calibrate made carries each row's row of the session's detections: session_rows gives it
    without matching (frame, camera, star, centroid) row by row, and the same rows as that matching."""
    import dataclasses

    session, cal = sample
    t = cal.detections
    assert t.made_from is session.detections
    fast = rs.session_rows(t, session)
    slow = rs.session_rows(dataclasses.replace(t, session_row=None, made_from=None), session)
    np.testing.assert_array_equal(fast, slow)
    det = session.detections
    np.testing.assert_array_equal(det.x_px[fast], t.x_px)
    np.testing.assert_array_equal(det.star_id[fast], t.star_id)
