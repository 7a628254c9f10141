"""Issue 19, the IMU in the inspection outputs: gyro_residuals.csv (writer, reader, its errors), the
report's IMU section and the rerun recording's IMU entities, on hand-made rows and on a shortened
paper-imu night (2-minute positions, ≈ 4 s to calibrate); a calibration without the IMU has none of them."""

import json
import re
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest

from factorgraph_cal.cli.main import main
from factorgraph_cal.estimation import imu
from factorgraph_cal.estimation.detections import OutputError
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.inspection import gyro as gy
from factorgraph_cal.inspection.viz import rerun_command
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim
from test_inspection import _decimals, parse_report, png_pixels, read_rrd

ARCSEC = np.pi / 648000
EARTH_RATE_ARCSEC_S = 15.041  # sidereal rate: the Earth's rotation that a gyro increment holds beside the turn


def _rows(n=6, seed=0):
    """Hand-made imu_residuals rows: one turn of 120° among increments of the Earth's rotation."""
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n):
        t_a = 1.0 + 12.0 * k + rng.uniform(0, 1e-3)
        rows.append({"frame_a": k, "frame_b": k + 1, "t_a_s": t_a, "t_b_s": t_a + 12.0,
                     "turn_deg": 120.0 + rng.normal() if k == 2 else 0.05 + 1e-4 * rng.normal(),
                     "e_arcsec": rng.normal(size=3) * 0.3, "sigma_arcsec": rng.uniform(0.2, 0.4, 3)})
    return rows


def test_csv_round_trip_is_exact(tmp_path):
    rows = _rows()
    g = gy.GyroResiduals.from_rows(rows)
    path = tmp_path / gy.GYRO_FILE
    path.write_text(g.to_csv(), encoding="utf-8")
    assert path.read_text().splitlines()[0] == ("frame_a,frame_b,t_a_s,t_b_s,turn_deg,e_mf_x_arcsec,e_mf_y_arcsec,"
                                                "e_mf_z_arcsec,sigma_mf_x_arcsec,sigma_mf_y_arcsec,sigma_mf_z_arcsec")
    back = gy.read_gyro_residuals(path)
    assert len(back) == len(rows)
    for k, r in enumerate(rows):  # repr floats round-trip: equal to the bit
        assert (back.frame_a[k], back.frame_b[k]) == (r["frame_a"], r["frame_b"])
        assert (back.t_a_s[k], back.t_b_s[k], back.turn_deg[k]) == (r["t_a_s"], r["t_b_s"], r["turn_deg"])
        assert back.e_arcsec[k].tolist() == list(r["e_arcsec"])
        assert back.sigma_arcsec[k].tolist() == list(r["sigma_arcsec"])
    assert back.is_turn.tolist() == [k == 2 for k in range(len(rows))]


@pytest.mark.parametrize("edit, where, expected", [
    (lambda L: L.__setitem__(0, L[0].replace("e_mf_x_arcsec", "ex")), "", "expected the header frame_a,frame_b"),
    (lambda L: L.__setitem__(3, L[3].replace(L[3].split(",")[6], "abc")), "row 3 (line 4) column 'e_mf_y_arcsec'",
     "expected a residual within ±648000″ (π rad), got 'abc'"),
    (lambda L: L.__setitem__(2, ",".join(L[2].split(",")[:9] + ["0.0"] + L[2].split(",")[10:])),
     "row 2 (line 3) column 'sigma_mf_y_arcsec'", "expected a positive sigma in arc-seconds, got 0.0"),
    (lambda L: L.__setitem__(4, ",".join(L[4].split(",")[:4] + ["-3"] + L[4].split(",")[5:])),
     "row 4 (line 5) column 'turn_deg'", "expected a rotation angle in [0, 180] degrees, got -3.0"),
    (lambda L: L.__setitem__(5, ",".join(L[5].split(",")[:3] + [L[5].split(",")[2]] + L[5].split(",")[4:])),
     "row 5 (line 6) column 't_b_s'", "expected the increment's end after its start"),
    (lambda L: L.__setitem__(1, "1,2,3"), "row 1 (line 2)", "expected 11 fields as in the header, got 3"),
    # a residual of 1e308″ made the report's plot a LinAlgError: a rotation's residual is at most π rad
    (lambda L: L.__setitem__(3, ",".join(L[3].split(",")[:5] + ["1e308"] + L[3].split(",")[6:])),
     "row 3 (line 4) column 'e_mf_x_arcsec'", "expected a residual within ±648000″ (π rad), got 1e+308"),
    (lambda L: L.__setitem__(3, ",".join(L[3].split(",")[:8] + ["1e300"] + L[3].split(",")[9:])),
     "row 3 (line 4) column 'sigma_mf_x_arcsec'", "expected a positive sigma in arc-seconds, got 1e+300"),
    (lambda L: L.__delitem__(slice(1, None)), "", "no row; expected one row per gyro increment"),
])
def test_a_malformed_file_is_refused_naming_file_row_and_expectation(tmp_path, edit, where, expected):
    lines = gy.GyroResiduals.from_rows(_rows()).to_csv().splitlines()
    edit(lines)
    path = tmp_path / gy.GYRO_FILE
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(OutputError) as exc:
        gy.read_gyro_residuals(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: {where}"), msg
    assert expected in msg, msg


# ----------------------------------------------------------------------------- a calibration with an IMU


@pytest.fixture(scope="module")
def imu_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("imu-report")
    cfg = sim.load_config("paper-imu")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    session = read_session(sim.write_simulation(sim.simulate(cfg, seed=2), root / "s"))
    out, plain = root / "out", root / "plain"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the short night's weak horizontal axes (12″ > 10″) are warned about
        assert main(["calibrate", str(session.path), "-o", str(out), "--rrd", str(out / "session.rrd"),
                     "--quiet"]) == 0
        assert main(["calibrate", str(session.path), "-o", str(plain), "--rrd", str(plain / "session.rrd"),
                     "--quiet", "--no-imu"]) == 0
    return session, out, plain


def _res(out):
    return json.loads((out / "results.json").read_text(encoding="utf-8"))


def _assert_shown(cells, key, v):
    """data-value is the number exactly; the text is it rounded to the shown decimals (half a unit of the
    last digit; for an exponent format, of the mantissa's)."""
    value, shown = cells[key]
    assert float(value) == pytest.approx(v, rel=1e-15, abs=0), key
    if "e" in shown:
        mant, ex = shown.split("e")
        assert abs(float(shown) - v) <= 0.5 * 10 ** (int(ex) - _decimals(mant)) * (1 + 1e-9), (key, shown, v)
    else:
        assert abs(float(shown) - v) <= 0.5 * 10 ** -_decimals(shown) * (1 + 1e-9), (key, shown, v)


def test_gyro_residuals_csv_holds_every_increment_and_the_turns_of_the_truth(imu_out):
    """One row per pair of consecutive calibrated frames; the increments over 1° are the night's 3 turns
    (paper-imu: 120° about the vertical, 26° about VF's x, 120° about the vertical), and each one's angle
    equals the true turn — the angle of R_enu_vf(a)ᵀ R_enu_vf(b) from truth.toml — within what the gyros add
    over the increment's Δt (rotations compose, so the angles differ by at most the angle of each addition):
    the Earth's rotation 15.04″/s · Δt, a bias of 3σ per axis (session.toml's gyro_bias_sigma_rad_s) · √3 · Δt
    and 3σ of the angle random walk N √(3 Δt)."""
    session, out, _ = imu_out
    g = gy.read_gyro_residuals(out / gy.GYRO_FILE)
    frames = sorted(f["frame"] for f in _res(out)["frames"])
    assert sorted(zip(g.frame_a.tolist(), g.frame_b.tolist())) == list(zip(frames[:-1], frames[1:]))
    truth = {f.frame: f.R_enu_vf for f in session.truth.frames}
    cfg = session.imu.config
    turns = np.flatnonzero(g.is_turn)
    assert len(turns) == 3
    for k in range(len(g)):
        true_deg = np.degrees(ro.angle_rad(truth[g.frame_a[k]].T @ truth[g.frame_b[k]]))
        dt = g.t_b_s[k] - g.t_a_s[k]
        tol_deg = (EARTH_RATE_ARCSEC_S * dt + (3 * cfg.gyro_bias_sigma_rad_s * np.sqrt(3) * dt
                                                + 3 * cfg.gyro_noise_rad_s_sqrt_hz * np.sqrt(3 * dt)) / ARCSEC) / 3600
        assert abs(g.turn_deg[k] - true_deg) <= tol_deg, (k, g.turn_deg[k], true_deg)
    assert sorted(np.round(g.turn_deg[turns]).tolist()) == pytest.approx([26, 120, 120], abs=1)
    assert np.all(g.sigma_arcsec > 0) and np.all(np.isfinite(g.e_arcsec))


def _fix_column(text):
    """The last cell (the weak axis's fix, or —) of each row of the observability table."""
    table = re.search(r'<table id="imu-observability">(.*?)</table>', text, re.S).group(1)
    return re.findall(r'data-key="imu\.axis\d\.sigma_arcsec".*?<td class="l">([^<]*)</td></tr>', table)


def test_the_report_shows_the_imu_section_with_the_numbers_of_results_json(imu_out):
    _, out, _ = imu_out
    im = _res(out)["imu"]
    text = (out / "report.html").read_text(encoding="utf-8")
    report = parse_report(out / "report.html")
    cells = report.cells
    assert 'id="imu-section"' in text
    for k, name in enumerate(("psi", "theta", "gamma")):
        _assert_shown(cells, f"imu.{name}_deg", im["ypr_deg"][k])
        _assert_shown(cells, f"imu.{name}_sigma_arcsec", im["ypr_sigma_arcsec"][k])
    for k, a in enumerate("xyz"):
        b, sb = im["gyro_bias_rad_s"][k], im["gyro_bias_sigma_rad_s"][k]
        _assert_shown(cells, f"imu.bias_{a}_rad_s", b)
        assert f">{b:.4e}</td>" in text  # the bias of results.json as formatted
        _assert_shown(cells, f"imu.bias_{a}_sigma_rad_s", sb)
        _assert_shown(cells, f"imu.bias_{a}_deg_h", np.degrees(b) * 3600)  # °/h = rad/s · 180/π · 3600
    _assert_shown(cells, "imu.gyro_variance_factor", im["gyro_variance_factor"])
    for name, unit in (("gyro_scale", "ppm"), ("accel_bias", "m_s2")):  # where session.toml [imu] has their σ
        for k, a in enumerate("xyz" if f"{name}_{unit}" in im else ""):
            _assert_shown(cells, f"imu.{name}_{a}_{unit}", im[f"{name}_{unit}"][k])
            _assert_shown(cells, f"imu.{name}_{a}_sigma_{unit}", im[f"{name}_sigma_{unit}"][k])
    assert ("gyro_scale_ppm" in im) == ("imu.gyro_scale_x_ppm" in cells)
    obs = im["observability"]
    for k, ax in enumerate(obs["axes"]):
        _assert_shown(cells, f"imu.axis{k}.sigma_arcsec", ax["sigma_arcsec"])
    assert _fix_column(text) == [a["fix"] if a in obs["weak"] else "—" for a in obs["axes"]]
    # a weak axis names its fix: the same covariance judged against a limit between its axes' sigmas
    P, R_vf_mf = np.array(im["rotation_covariance_rad2"]), np.array(im["rotation_vf_mf"])
    R_typ = np.array(_res(out)["frames"][0]["rotation"])
    sig = sorted(a["sigma_arcsec"] for a in imu.observability(P, R_vf_mf, R_typ, np.inf)["axes"])
    limit = 0.5 * (sig[0] + sig[1])  # the two larger axes weak, the smallest not
    im2 = dict(im, observability=imu.observability(P, R_vf_mf, R_typ, limit))
    assert len(im2["observability"]["weak"]) == 2
    text2 = "\n".join(gy.section_html({"imu": im2}, None))
    assert _fix_column(text2) == [a["fix"] if a in im2["observability"]["weak"] else "—"
                                  for a in im2["observability"]["axes"]]
    assert f"weak: σ above {limit:g}″" in text2 and "no residual plot" in text2
    # the residual plot is drawn (≥ 300 px, not blank), and the per-turn table holds the CSV's turns
    px = png_pixels(report.figures["plot-gyro-residuals"])
    assert min(px.shape[:2]) >= 300
    rgb = np.round(px[..., :3].reshape(-1, 3) * 255).astype(np.int64)
    assert len(np.unique(rgb @ np.array([65536, 256, 1]))) > 20 and np.mean(np.all(rgb > 250, axis=1)) < 0.97
    g = gy.read_gyro_residuals(out / gy.GYRO_FILE)
    for k in np.flatnonzero(g.is_turn):
        _assert_shown(cells, f"imu.turn{k}.turn_deg", g.turn_deg[k])
        for j, a in enumerate("xyz"):
            _assert_shown(cells, f"imu.turn{k}.e_{a}_arcsec", g.e_arcsec[k, j])
    assert not [c for c in cells if c.startswith("imu.turn") and int(c.split(".")[1][4:]) not in
                set(np.flatnonzero(g.is_turn).tolist())]  # within-position increments are not in the table


def test_fgcal_report_reads_gyro_residuals_and_refuses_a_malformed_one(imu_out, tmp_path, capsys):
    _, out, _ = imu_out
    again = shutil.copytree(out, tmp_path / "again")
    (again / "report.html").unlink()
    assert main(["report", str(again), "--quiet"]) == 0
    assert 'id="plot-gyro-residuals"' in (again / "report.html").read_text(encoding="utf-8")
    bad = shutil.copytree(out, tmp_path / "bad")
    lines = (bad / gy.GYRO_FILE).read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split(",")[8], "nan", 1)  # σ_x of the second increment
    (bad / gy.GYRO_FILE).write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main(["report", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{bad / gy.GYRO_FILE}: row 2 (line 3) column 'sigma_mf_x_arcsec': expected a positive sigma" in err


@pytest.mark.parametrize("edit,where", [
    (lambda im: im.update(ypr_deg="x"), "'imu'.ypr_deg"),  # was an IndexError in the report
    (lambda im: im.update(observability={"axes": "x"}), "'imu'.observability"),  # was a KeyError
    (lambda im: im["observability"]["axes"][0].update(sigma_arcsec=float("nan")), "'imu'.observability.axes[0]"),
    (lambda im: im.update(ypr_sigma_arcsec=[float("nan")] * 3), "'imu'.ypr_sigma_arcsec"),
    (lambda im: im.update(gyro_bias_sigma_rad_s=[-1.0, 0.0, 0.0]), "'imu'.gyro_bias_sigma_rad_s"),
    (lambda im: im.update(rotation_vf_mf=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "'imu'.rotation_vf_mf"),
    (lambda im: im.update(gyro_variance_factor=float("inf")), "'imu'.gyro_variance_factor"),
    (lambda im: im.update(mode="both"), "'imu'.mode"),
])
def test_a_tampered_imu_section_is_one_line_exit_2(imu_out, tmp_path, capsys, edit, where):
    """fgcal report on results.json's imu section tampered: one line naming results.json and the key (the
    report had tracebacks for these, and took NaN sigmas and a non-orthonormal R_vf_mf)."""
    _, out, _ = imu_out
    bad = shutil.copytree(out, tmp_path / "bad")
    res = _res(bad)
    edit(res["imu"])
    (bad / "results.json").write_text(json.dumps(res), encoding="utf-8")
    capsys.readouterr()
    assert main(["report", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fgcal: error: {bad / 'results.json'}") and f"key {where}" in err, err
    assert err.count("\n") == 1


def test_the_recording_holds_the_imu_attitude_and_the_gyro_residuals(imu_out):
    """world/vf/mf (static R_vf_mf), the IMU's attitude per calibrated frame and the gyro residuals per
    increment. The logged R_enu_mf is R_enu_vf · R_vf_mf of results.json (float64 scalars: 1e-9°), and it is
    free of the estimated VF's constant offset D from the true VF: with R_enu_vf = R_true D ε and
    R_vf_mf = Dᵀ Q_true η, its error against truth.toml's R_true Q_true is at most |ε| + |η| (rotation angles
    add under composition) — ε the frame's own attitude error (D removed, from the truth), |η| within 3 × the
    root of the trace of R_vf_mf's covariance."""
    session, out, _ = imu_out
    res = _res(out)
    reader, info = read_rrd(out / "session.rrd")
    assert {"/world/vf/mf", "/world/vf/mf/axes"} <= info["static"]
    n = len(res["frames"])
    for name in ("psi_deg", "theta_deg", "gamma_deg"):
        assert info["rows"][f"/attitude_mf/{name}"] == n and info["timelines"][f"/attitude_mf/{name}"] == {"frame",
                                                                                                           "utc"}
    g = gy.read_gyro_residuals(out / gy.GYRO_FILE)
    for a in "xyz":
        assert info["rows"][f"/gyro/e_over_sigma_{a}"] == len(g)
    # the logged values, per frame
    series: dict = {}
    for chunk in reader.stream():
        if chunk.entity_path.startswith(("/attitude_mf/", "/gyro/")):
            rb = chunk.to_record_batch()
            for f, v in zip(rb.column("frame").to_pylist(), rb.column("Scalars:scalars").to_pylist()):
                series.setdefault(chunk.entity_path, {})[f] = v[0]
    z = dict(zip(g.frame_b.tolist(), g.normalized))
    for j, a in enumerate("xyz"):
        assert series[f"/gyro/e_over_sigma_{a}"] == pytest.approx({f: v[j] for f, v in z.items()}, rel=1e-12)
    truth = {f.frame: f.R_enu_vf for f in session.truth.frames}
    R_vf_mf_true = np.array(session.truth.extra["imu"]["rotation_vf_mf"])
    R_vf_mf = np.array(res["imu"]["rotation_vf_mf"])
    frames = {fr["frame"]: np.array(fr["rotation"]) for fr in res["frames"]}
    U, _, Vt = np.linalg.svd(sum(truth[f].T @ R for f, R in frames.items()))
    D = U @ Vt  # R_true ᵀ R_est, common to all frames
    eta_max = 3 * np.sqrt(np.trace(np.array(res["imu"]["rotation_covariance_rad2"])))
    for f, R_enu_vf in frames.items():
        ypr = [series[f"/attitude_mf/{name}"][f] for name in ("psi_deg", "theta_deg", "gamma_deg")]
        np.testing.assert_allclose(ypr, ro.ypr_deg_from_matrix(R_enu_vf @ R_vf_mf), rtol=0, atol=1e-9)
        err = ro.angle_rad(ro.matrix_from_ypr_deg(ypr).T @ truth[f] @ R_vf_mf_true)
        eps = ro.angle_rad(D.T @ truth[f].T @ R_enu_vf)
        assert err <= eps + eta_max, (f, err / ARCSEC, eps / ARCSEC, eta_max / ARCSEC)
    views = set()
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            views.add(rb.column("ViewBlueprint:space_origin").to_pylist()[0][0])
    assert {"/attitude_mf", "/gyro", "/attitude"} <= views
    check = subprocess.run(rerun_command() + ["rrd", "verify", str(out / "session.rrd")], capture_output=True,
                           text=True)  # rerun itself loads and interprets every chunk
    assert check.returncode == 0 and "verified without error" in check.stdout + check.stderr, check.stderr[-2000:]


def test_without_the_imu_no_gyro_residuals_no_section_no_imu_entities(imu_out):
    _, _, plain = imu_out
    assert _res(plain)["imu"] is None
    assert not (plain / gy.GYRO_FILE).exists()
    text = (plain / "report.html").read_text(encoding="utf-8")
    assert 'id="imu-section"' not in text and "imu." not in "".join(parse_report(plain / "report.html").cells)
    _, info = read_rrd(plain / "session.rrd")
    assert not [e for e in info["rows"] if e.startswith(("/world/vf/mf", "/attitude_mf", "/gyro"))]


def test_a_gyro_file_beside_results_without_imu_is_refused(imu_out, tmp_path):
    _, out, plain = imu_out
    mixed = shutil.copytree(plain, tmp_path / "mixed")
    shutil.copy(out / gy.GYRO_FILE, mixed / gy.GYRO_FILE)
    with pytest.raises(OutputError, match="present, but results.json has no imu section"):
        gy.load(mixed, _res(mixed))


def test_a_recording_on_a_full_disk_is_one_line_naming_its_path(imu_out, tmp_path, capsys, monkeypatch):
    """calibrate --rrd with the recording's file system full (rerun's file writer raised "Failed to write: No
    space left on device" as a RuntimeError traceback): exit 2, one line naming the recording's path, and no
    output left. The disk is made full by sending rerun's writes to /dev/full (ENOSPC on every write)."""
    import rerun as rr

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    session, _, _ = imu_out
    save = rr.RecordingStream.save
    monkeypatch.setattr(rr.RecordingStream, "save", lambda self, path, **kw: save(self, "/dev/full", **kw))
    out, rrd = tmp_path / "out", tmp_path / "elsewhere" / "night.rrd"
    rrd.parent.mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["calibrate", str(session.path), "-o", str(out), "--rrd", str(rrd), "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the rerun recording could not be written" in err, err
    assert str(rrd.parent) in err and "No space left on device" in err
    assert not out.exists() and not rrd.exists()
