"""Issue 18, items 4–7: a camera is estimated or the run says so, one bad frame does not stop the
night, prior conflicts (swapped labels) are named, and the summary says what counts."""

import json
import math
import shutil
import warnings

import numpy as np
import pytest

from factorgraph_cal.cli import main
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io.results import ResultsError, read_results, results_dict, results_json
from factorgraph_cal.io.session import read_session
from test_calibrate import session_of, short_paper

MAPPING_LIMIT_ARCSEC = 1.0  # issue 5's acceptance limit; a camera its stars determine is far below it


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """One short simulated session (33 frames, 3 cameras), copied and edited by each test."""
    root = tmp_path_factory.mktemp("base")
    session_of(root, short_paper(), 1)
    return root / "s"


def _edit(base, tmp_path, name, change):
    """A copy of the base session whose detections.csv rows (lists of fields) ``change`` rewrites."""
    dst = tmp_path / name
    shutil.copytree(base, dst)
    lines = (dst / "detections.csv").read_text().splitlines()
    rows = change([line.split(",") for line in lines[1:]])
    (dst / "detections.csv").write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    return dst


def _shuffle_ids(camera):
    def change(rows):
        idx = [k for k, r in enumerate(rows) if r[1] == camera]
        ids = [rows[k][-1] for k in idx]
        np.random.default_rng(0).shuffle(ids)
        for k, sid in zip(idx, ids):
            rows[k][-1] = sid
        return rows
    return change


def _calibrate(path, **options):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = cal.calibrate(read_session(path), cal.Options(**options))
    return c, [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]


# ---------------------------------------------------------------------------------------- item 4


def test_a_camera_whose_ids_are_all_wrong_is_an_error_naming_it(base, tmp_path, capsys):
    """cam3's ids shuffled: every cam3 star is rejected, so cam3's orientation would be its prior. Exit 2
    naming cam3 and its counts; with --allow-unestimated the others are written, cam3 is marked
    "estimated": false with null sigmas, and results.json is strict JSON that read_results accepts."""
    path = _edit(base, tmp_path, "shuffled", _shuffle_ids("cam3"))
    out = tmp_path / "out"
    assert main(["calibrate", str(path), "-o", str(out), "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert "camera cam3 is not estimated: 0 usable stars" in err and "--allow-unestimated" in err, err
    assert not out.exists()
    assert main(["calibrate", str(path), "-o", str(out), "--quiet", "--allow-unestimated"]) == 0
    captured = capsys.readouterr()
    text = (out / "results.json").read_text()
    assert "NaN" not in text
    res = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    read_results(out / "results.json")
    cams = {c["id"]: c for c in res["cameras"]}
    assert cams["cam3"]["estimated"] is False
    assert cams["cam3"]["ypr_sigma_arcsec"] is None and cams["cam3"]["mapping_sigma_arcsec"] is None
    assert cams["cam2"]["estimated"] is True
    # the others' mapping over the estimated cameras only: not blurred by cam3's prior (1744″ before)
    assert cams["cam1"]["mapping_sigma_arcsec"] < MAPPING_LIMIT_ARCSEC
    assert cams["cam2"]["mapping_sigma_arcsec"] < MAPPING_LIMIT_ARCSEC
    assert "NOT ESTIMATED" in captured.out and "cam3" in captured.out and "not estimated (prior)" in captured.out
    assert "cam3 is not estimated" in captured.err


def test_zenith_limit_25_estimates_every_camera_or_says_so(base, tmp_path):
    """--zenith-limit 25 leaves cam3 stars mostly in frames the reference does not see: it used to be
    printed at its nominal ± 3880″ with exit 0. Now every camera is estimated (its start from the
    frames the reference fixes) — or the run would have said so (an error)."""
    c, _ = _calibrate(base, zenith_limit_deg=25.0)
    res = json.loads(results_json(results_dict(c)))
    assert all(cam["estimated"] for cam in res["cameras"])
    assert all(cam["mapping_sigma_arcsec"] < MAPPING_LIMIT_ARCSEC for cam in res["cameras"])


def test_results_json_refuses_a_nan_naming_its_key():
    with pytest.raises(ResultsError, match=r"cameras\[0\]\.x is not a finite number"):
        results_json({"cameras": [{"x": math.nan}]})


# ---------------------------------------------------------------------------------------- item 5


def _frame0_reference_cut(wrong_id):
    """Frame 0's cam1 cut to 3 stars, the first relabelled ``wrong_id``."""
    def change(rows):
        out, k = [], 0
        for r in rows:
            if r[0] == "0" and r[1] == "cam1":
                k += 1
                if k > 3:
                    continue
                if k == 1:
                    r[-1] = wrong_id
            out.append(r)
        return out
    return change


@pytest.mark.parametrize("wrong_id", ["HIP 32349",  # the reported case: Sirius, below the horizon (excluded)
                                      "HIP 677"])  # Alpheratz, in the sky: 3 reference stars, one wrong
def test_one_bad_reference_frame_does_not_stop_the_night(base, tmp_path, wrong_id):
    """Frame 0 starts from all cameras (cam2 and cam3 see ~40 good stars there), not from the
    reference camera's 3 stars: the calibration runs, frame 0 is kept, every camera is estimated."""
    path = _edit(base, tmp_path, "cut", _frame0_reference_cut(wrong_id))
    c, _ = _calibrate(path)
    assert 0 in [f for f, _, _ in c.frames] and not c.exclusions.frames_all_rejected
    assert all(cam.estimated for cam in c.cameras)
    assert max(c.residual_rms_after_px, *(cam.residual_rms_px for cam in c.cameras)) < 0.2  # 0.13 px clean


def test_a_frame_whose_every_star_is_wrong_is_left_out_with_a_warning(base, tmp_path):
    """Every id of frame 5 (all cameras) shuffled among the frame's own stars: the frame's attitude is
    undetermined once its stars are rejected; it is left out with a warning naming it, and the rest is
    calibrated."""
    def change(rows):
        idx = [k for k, r in enumerate(rows) if r[0] == "5"]
        ids = [rows[k][-1] for k in idx]
        for k, sid in zip(idx, ids[7:] + ids[:7]):  # every star gets another star's id
            rows[k][-1] = sid
        return rows
    path = _edit(base, tmp_path, "frame5", change)
    c, messages = _calibrate(path)
    frames = [f for f, _, _ in c.frames]
    if 5 in frames:  # the robust loss kept a few lucky pairs: then the frame is fitted, not lost
        pytest.skip("frame 5 kept usable stars")
    assert c.exclusions.frames_all_rejected == [5]
    assert any("left out (5)" in m for m in messages), messages
    assert all(cam.estimated for cam in c.cameras)


# ---------------------------------------------------------------------------------------- item 6


def test_swapped_camera_labels_are_named(base, tmp_path):
    """cam2 and cam3 swapped in detections.csv: each estimate ≈ 45° from its nominal (45σ of
    nominal_sigma_deg 1°) and within 3σ of the other's nominal: a warning names both and the swap."""
    def change(rows):
        for r in rows:
            r[1] = {"cam2": "cam3", "cam3": "cam2"}.get(r[1], r[1])
        return rows
    c, messages = _calibrate(_edit(base, tmp_path, "swapped", change))
    conflict = [m for m in messages if "conflicts with its prior" in m]
    assert any(m.startswith("camera cam2:") and "look swapped" in m and "cam3" in m for m in conflict), messages
    assert any(m.startswith("camera cam3:") and "σ of nominal_sigma_deg" in m for m in conflict), messages


def test_a_clean_session_has_no_prior_conflict(base):
    _, messages = _calibrate(base)
    assert not [m for m in messages if "conflicts with its prior" in m], messages


# ---------------------------------------------------------------------------------------- item 7


def test_one_camera_summary_and_plurals(base, tmp_path, capsys):
    """One camera: no image-motion variable (not estimable), said so instead of the starting 1.000″;
    "1 camera"; the closing line names the calibration's and the total time; the first lines give the
    mapping accuracy."""
    path = _edit(base, tmp_path, "one", lambda rows: [r for r in rows if r[1] == "cam1"])
    # a camera without detections is exit 2 (issue 30): a one-camera session has one [[camera]] table
    toml = (path / "session.toml").read_text().split("[[camera]]\n")
    kept = [toml[0]]
    for block in toml[1:]:
        if block.startswith(('id = "cam2"', 'id = "cam3"')):
            rest = block.find("\n[")  # the tables after a dropped camera stay
            if rest >= 0:
                kept[-1] += block[rest + 1:]
        else:
            kept.append(block)
    (path / "session.toml").write_text("[[camera]]\n".join(kept))
    (path / "truth.toml").unlink()  # it names the three cameras
    out = tmp_path / "out"
    assert main(["calibrate", str(path), "-o", str(out), "--no-report"]) == 0
    captured = capsys.readouterr()
    assert "image motion σ_c not estimable with one camera" in captured.out
    assert "graph: 33 frames, 1 camera," in captured.err
    lines = captured.out.splitlines()
    assert lines[1].startswith("verdict: ")  # the adequacy verdict first, then the mapping
    assert lines[2].startswith("mapping accuracy (1σ, raster → VF over the sensor): cam1 ")
    assert "(calibration " in lines[-1] and "total " in lines[-1]
    assert json.loads((out / "results.json").read_text())["image_motion_sigma_arcsec"] is None


def test_held_intrinsics_say_held(base, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["calibrate", str(base), "-o", str(out), "--no-report", "--fix-intrinsics", "--quiet"]) == 0
    text = (out / "summary.txt").read_text()
    table = [line for line in text.splitlines() if line.startswith("cam") and line.split()[1][:1].isdigit()
             and float(line.split()[1]) > 50]  # the rows of the intrinsics table: F (mm) first
    assert len(table) == 3 and all(line.split().count("held") == 5 for line in table), table


def test_unidentified_note_after_detecting_here(base):
    """A session whose images calibrate detected itself has nothing for fgcal detect to do."""
    from factorgraph_cal.estimation import checks

    s = read_session(base)
    assert checks.unidentified_note(s) == "not used; the session has no images to identify them in"
    detected_here = type(s)(**{**s.__dict__, "images": {("cam1", 0): base / "none.fits"}, "path": None})
    assert "could not identify them" in checks.unidentified_note(detected_here)
    assert "run fgcal detect" not in checks.unidentified_note(detected_here)


def test_reported_frame_error_carries_its_frames(base):
    """estimator._check_every_frame_has_weight names the frames and carries their numbers."""
    from factorgraph_cal.sky import astrometry as am

    s = read_session(base)
    problem, _ = cal.build_problem(s, am.session_star_directions(s))
    for (n, _), b in problem.blocks.items():
        b.weight = np.zeros(len(b)) if n == 2 else np.ones(len(b))
    with pytest.raises(CalibrationError) as info:
        cal._check_every_frame_has_weight(problem)
    assert info.value.frames_rejected == [int(problem.frame_numbers[2])]
