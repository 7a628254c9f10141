"""Issue 18: a calibration used on another night of the same unit, and refused for other cameras.

Night 1 is the paper preset with 7-minute positions (108 frames, ≈ 6400 stars), calibrated; night 2 is
``fgcal simulate --unit night1/truth.toml`` the next night at another hour (another sky), with 2 % wrong
ids of which half are near misses (``noise.wrong_id_near_fraction = 0.5``), and of those half the id of a
neighbouring catalog star not detected in the field (``noise.wrong_id_undetected_fraction = 0.5``): the
calibration knows none of them, so the virtual camera must reject them itself (analysis/consensus.py).
"""

import argparse
import csv

import numpy as np
import pytest

from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.analysis.study import _truth_variance
from factorgraph_cal.cli import main
from factorgraph_cal.cli.sessions import cmd_simulate
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.session import duplicate_id_mask, read_session
from factorgraph_cal.simulation import simulate as sim

ARCSEC = vcm.ARCSEC_RAD
CHI2_3_AT_3SIGMA = 14.16  # χ²(3) quantile at 0.9973 (the two-sided 3σ probability of one Gaussian)
POSITION_S = 420.0


def _config_toml(path, **noise):
    """A --config file: the preset's positions cut to POSITION_S, the next night at 22:30 UTC, ``noise``."""
    cfg = sim.load_config("paper")
    lines = ['[scene]', 'name = "paper-night-two"', 'start_utc = "2023-10-04T22:30:00Z"', "", "[noise]"]
    lines += [f"{k} = {v!r}" for k, v in noise.items()]
    for p in cfg["position"]:
        lines += ["", "[[position]]", f"heading_deg = {p['heading_deg']!r}", f"tilt_deg = {p['tilt_deg']!r}",
                  f"duration_s = {POSITION_S!r}"]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _simulate(out, unit, config, seed):
    args = argparse.Namespace(preset="paper", config=config, seed=seed, images=False, quiet=True, output=out,
                              unit=unit)
    assert cmd_simulate(args) == 0
    return out


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    root = tmp_path_factory.mktemp("nights")
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = POSITION_S
    n1 = sim.write_simulation(sim.simulate(cfg, seed=11), root / "night1")
    assert main(["calibrate", str(n1), "-o", str(root / "cal"), "--no-report", "--quiet"]) == 0
    conf = _config_toml(root / "night2.toml", wrong_id_fraction=0.02, wrong_id_near_fraction=0.5,
                        wrong_id_undetected_fraction=0.5)
    n2 = _simulate(root / "night2", n1 / "truth.toml", conf, seed=12)
    return root, n1, n2, root / "cal" / "results.json"


def _constant_offset(R_true: dict, R_est: dict) -> np.ndarray:
    """The one constant rotation D between the true and the estimated VF: nearest to Σ R_trueᵀ R_est."""
    U, _, Vt = np.linalg.svd(sum(R_true[f].T @ R_est[f] for f in R_est))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def test_the_calibration_of_night_one_gives_night_twos_attitude_within_its_error_model(nights, capsys):
    """``fgcal attitude`` on night 2 with night 1's calibration, against night 2's true attitudes with the
    one constant VF offset D removed (the reference camera's calibrated principal point moves VF, 16.8″
    here, and no attitude can see it):

    * per-frame RMS ≤ 3″ (the issue's bound; measured 0.87″ — without the screening ≈ 2480″, and no frame
      within 3σ of its P_θ);
    * every wrong id that reached the attitude (not already excluded as a duplicate id or beyond the
      zenith limit: 38 of the 96) is among the rejected: the CSV's n_rejected total ≥ their number
      (measured: 38 rejected, all of them wrong ids);
    * ≥ 99 % of frames within 3σ: the 3-D error's χ² against its prediction below 14.16. The prediction
      is P_θ's noise parts plus the calibration part that D does not take out (``study._truth_variance``:
      ``P_fl + P_im + (J − J̄) P_cal (J − J̄)ᵀ``); against P_θ's total, which also holds the calibration
      error that D removes, the χ² is smaller still (also asserted). Measured: mean χ² 3.35 (3 expected),
      107 of the 108 frames below 14.16 (99.1 %; frame 67 at 22.4, 3.9σ about VF's z axis, no wrong id in
      it); against the total, mean 0.43 and all below 14.16."""
    root, n1, n2, res = nights
    out = root / "attitude.csv"
    assert main(["attitude", str(n2), "--calibration", str(res), "-o", str(out)]) == 0
    said = capsys.readouterr().out
    assert "calibration of session 'paper-moscow-2023-10-03' (2023-10-03), applied to session " \
           "'paper-night-two' (2023-10-04)" in said
    rows = list(csv.DictReader(out.open(encoding="utf-8")))
    assert list(rows[0])[-2:] == ["n_stars", "n_rejected"]
    s2 = read_session(n2)
    R_true = {f.frame: f.R_enu_vf for f in s2.truth.frames}
    R_est = {int(r["frame"]): ro.matrix_from_ypr_deg([float(r["psi_deg"]), float(r["theta_deg"]),
                                                      float(r["gamma_deg"])]) for r in rows}
    assert len(R_est) == len(s2.frames)
    D = _constant_offset(R_true, R_est)
    err = {f: ro.log_so3((R_true[f] @ D).T @ R_est[f]) for f in R_est}
    rms = np.sqrt(np.mean([np.sum(e**2) for e in err.values()])) / ARCSEC
    assert rms <= 3.0, rms

    # the wrong ids that reached the attitude: not a duplicate id in its (frame, camera), within the zenith limit
    det = s2.detections
    wrong = {tuple(w) for w in s2.truth.extra["wrong_identifications"]}
    vc = vcm.VirtualCamera.from_results(res, s2)
    stars = vcm.frame_stars(s2, vc)
    present = 0
    for f, fs in stars.items():
        m = det.frame == f
        ids = dict(zip(zip(det.camera[m].tolist(), det.x_px[m].tolist()), det.star_id[m].tolist()))
        present += sum((f, c, ids[c, x]) in wrong for c, x in zip(fs.camera.tolist(), fs.x_px.tolist()))
    assert present >= 0.3 * len(wrong)  # most wrong ids reach it: the duplicates alone do not catch them
    assert duplicate_id_mask(det.frame, det.camera, det.star_id).sum() < 2 * len(wrong)
    assert sum(int(r["n_rejected"]) for r in rows) >= present

    from factorgraph_cal.analysis import consensus

    screened = consensus.screen(vc, stars)
    parts = {f: vcm.attitude_of(vc, screened[f])[1] for f in R_est}
    J_mean = np.mean([p["calibration_jacobian"] for p in parts.values()], axis=0)
    chi2, chi2_total = [], []
    for f, p in parts.items():
        P = p["fluctuation"] + p["image_motion"]
        dJ = p["calibration_jacobian"] - J_mean
        P = P + dJ @ vc.covariance @ dJ.T
        assert np.trace(P) == pytest.approx(_truth_variance(vc, p, J_mean), rel=1e-9)
        chi2.append(err[f] @ np.linalg.solve(P, err[f]))
        chi2_total.append(err[f] @ np.linalg.solve(p["total"], err[f]))
    assert np.mean(np.array(chi2) < CHI2_3_AT_3SIGMA) >= 0.99, sorted(chi2)[-5:]
    assert np.mean(np.array(chi2_total) < CHI2_3_AT_3SIGMA) >= 0.99


def _other_unit(root, change):
    """A simulated unit whose cameras differ from the paper unit's by ``change`` (a config dict edit)."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    change(cfg)
    return sim.write_simulation(sim.simulate(cfg, seed=5), root)


@pytest.mark.parametrize("change, named", [
    (lambda cfg: cfg["camera"][1].update(width_px=1536), "'cam2' is 2048 × 2048 px in the calibration, 1536 × 2048"),
    (lambda cfg: cfg["camera"][2].update(pixel_size_um=5.5), "'cam3' has 6.9 µm pixels in the calibration, 5.5 µm"),
    (lambda cfg: cfg["camera"][2].update(id="camX"), "its camera 'cam3' is not in the session"),
])
def test_a_calibration_of_other_cameras_is_refused_by_attitude_and_study(nights, tmp_path, capsys, change, named):
    """Camera ids, sensor sizes and pixel sizes of results.json against the session: exit 2, one line naming
    the camera and both values; nothing written."""
    _, _, _, res = nights
    other = _other_unit(tmp_path / "other", change)
    for cmd, out, more in (("attitude", tmp_path / "a.csv", []), ("study", tmp_path / "study", ["--quiet"])):
        assert main([cmd, str(other), "--calibration", str(res), "-o", str(out), *more]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fgcal: error: ") and err.count("\n") == 1, err
        assert named in err and "does not belong to session" in err, err
        assert not out.exists()


def test_a_calibration_of_another_unit_with_the_same_sensors_loses_the_moved_camera(nights, tmp_path, capsys):
    """The same ids and sensors but cam2 turned by 2° (7.6 px … 537 px on its sensor, ≫ any σ): the ids
    check passes, and in each frame the screening finds cam2's stars against the others' — where cam1 and
    cam3 hold the majority they give the attitude and all of cam2's stars are rejected (the CSV's
    n_rejected), elsewhere the frame has no attitude; a warning names cam2 (all its stars lost; cam1 and cam3 lose the
    stars of the frames without a majority, and may be named too)."""
    _, _, _, res = nights

    def turn(cfg):
        cfg["camera"][1]["ypr_deg"] = [v + d for v, d in zip(cfg["camera"][1]["ypr_deg"], (0.0, 2.0, 0.0))]
    other = _other_unit(tmp_path / "other", turn)
    out = tmp_path / "a.csv"
    assert main(["attitude", str(other), "--calibration", str(res), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "fgcal: warning: " in err and "stars of camera cam2 (100 %)" in err
    rows = list(csv.DictReader(out.open(encoding="utf-8")))
    s = read_session(other)
    vc = vcm.VirtualCamera.from_results(res, s)
    n_cam2 = {f: int(np.sum(fs.camera == "cam2")) for f, fs in vcm.frame_stars(s, vc).items()}
    assert rows and all(int(r["n_rejected"]) >= n_cam2[int(r["frame"])] for r in rows)


def test_study_on_night_two_is_measured_against_its_own_attitudes(nights, capsys):
    """On another night the calibration's ψ_n are not the night's attitudes: the study takes the virtual
    camera's all-star attitude of each frame instead (said on stderr), and every configuration's σ_X at
    R = 10 and 17 is within ±30 % of its prediction (measured 0.85–1.08; the sampling spread of an RMS over
    n ≈ 45 frames is ≈ 1/√(2n) ≈ 10 %, the bound 3× that; the wrong ids, left in, gave σ_X ≫ 100″)."""
    root, _, n2, res = nights
    out = root / "study2"
    assert main(["study", str(n2), "--calibration", str(res), "-o", str(out)]) == 0
    cap = capsys.readouterr()
    assert "ψ_n is the virtual camera's attitude" in cap.err
    rows = list(csv.DictReader((out / "study.csv").open(encoding="utf-8")))
    judged = 0
    for r in rows:
        if int(r["R"]) in (10, 17):
            ratio = float(r["sigma_arcsec"]) / float(r["predicted_sigma_arcsec"])
            assert 0.7 <= ratio <= 1.3, (r["configuration"], r["R"], ratio)
            judged += 1
    assert judged >= 12
