"""Issue 8: residuals.csv, report.html and the rerun recording, on a small simulated session (no
images) and on the rendered sample (images), all headless."""

import base64
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict
from html.parser import HTMLParser

import numpy as np
import pytest

import helpers
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.cli import main
from factorgraph_cal.estimation.detections import read_residuals
from factorgraph_cal.io.session import read_session

# the quiver/coverage/… plots are 90 dpi figures of ≥ 5 × 3.4 in: anything smaller is a broken figure
MIN_PLOT_SIDE_PX = 300


def tiny_paper():
    """The paper preset with 36-s positions: 12 frames, ≈ 700 stars, about a second to calibrate; 2 %
    misidentified stars (the preset's 0.5 % would leave ≈ 3, perhaps none) so that outliers are drawn."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    cfg["noise"]["wrong_id_fraction"] = 0.02
    return cfg


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    session_dir = sim.write_simulation(sim.simulate(tiny_paper(), seed=5), root / "s")
    out = root / "out"
    assert main(["calibrate", str(session_dir), "-o", str(out), "--rrd", str(out / "session.rrd"), "--quiet"]) == 0
    return read_session(session_dir), out


@pytest.fixture(scope="module")
def with_images(tmp_path_factory):
    """The rendered sample (2 cameras × 2 frames with FITS images); two frames do not determine free
    intrinsics, so they are held."""
    out = tmp_path_factory.mktemp("inspect-img") / "out"
    rrd = out.parent / "elsewhere" / "img.rrd"  # a recording outside OUT is written on its own
    assert main(["calibrate", str(helpers.SAMPLE_IMAGES), "-o", str(out), "--fix-intrinsics", "--rrd", str(rrd),
                 "--quiet"]) == 0
    return read_session(helpers.SAMPLE_IMAGES), out, rrd


# ----------------------------------------------------------------------------- residuals.csv


def test_residuals_reproduce_the_solver(small):
    """The record's residuals are the solver's: the used-star RMS per camera equals results.json's
    residual_rms_px (both float64 from the same equation; CSV floats round-trip exactly, so 1e-12
    relative is rounding in the sums), and its weights and statuses tell what results.json counts: the
    stars in the fit (finite weight) per camera, the down-weighted ones (weight < 1: outliers and the
    misidentified the fit kept at weight 0), and those beyond the zenith limit (beyond_zenith, or
    misidentified beyond it)."""
    session, out = small
    res = json.loads((out / "results.json").read_text())
    t = read_residuals(out / "residuals.csv")
    assert len(t) == int(session.detections.identified.sum())
    for cam in res["cameras"]:
        m = (t.camera == cam["id"]) & (t.status == "used")
        rms = np.sqrt(np.mean((t.ex_px[m] ** 2 + t.ey_px[m] ** 2) / 2))
        assert rms == pytest.approx(cam["residual_rms_px"], rel=1e-12)
        n_cam = int(np.sum((t.camera == cam["id"]) & np.isfinite(t.weight)))
        assert n_cam == cam["n_stars"]
        assert np.all(t.weight[m] == 1.0) and np.all(t.sigma_px[m] > 0)
    down = t.weight < 1.0
    assert int(np.sum((t.status == "misidentified") & down)) >= 1  # the 2 % wrong ids: some fall in the fit
    assert set(t.status[down]) <= {"outlier", "misidentified"} and np.all(down[t.status == "outlier"])
    assert int(np.sum(down)) == res["n_outliers"]
    assert sorted(map(tuple, res["outliers"])) == sorted(
        (int(f), c, s) for f, c, s in zip(t.frame[down], t.camera[down], t.star_id[down]))
    beyond = (t.status == "beyond_zenith") | ((t.status == "misidentified") & (t.zenith_deg > res["zenith_limit_deg"]))
    assert int(np.sum(beyond)) == len(res["excluded"]["beyond_zenith_limit"])
    assert np.all(np.isnan(t.weight[beyond]))
    # predicted positions: within 1 px of the measured centroid for the used stars (residuals ~0.1 px)
    used = t.status == "used"
    assert np.max(np.hypot(t.x_px[used] - t.x_pred_px[used], t.y_px[used] - t.y_pred_px[used])) < 1.0


# ----------------------------------------------------------------------------- report.html


class _Report(HTMLParser):
    def __init__(self):
        super().__init__()
        self.figures, self.cells, self._figure, self._cell = {}, {}, None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "figure":
            self._figure = a["id"]
        elif tag == "img" and self._figure:
            self.figures[self._figure] = a["src"]
        elif tag == "td" and "data-key" in a:
            self._cell = [a["data-key"], a["data-value"], ""]

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[2] += data

    def handle_endtag(self, tag):
        if tag == "figure":
            self._figure = None
        elif tag == "td" and self._cell is not None:
            self.cells[self._cell[0]] = (self._cell[1], self._cell[2])
            self._cell = None


def parse_report(path) -> _Report:
    p = _Report()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def png_pixels(src: str) -> np.ndarray:
    import matplotlib.image as mpimg

    assert src.startswith("data:image/png;base64,")
    data = base64.b64decode(src.split(",", 1)[1], validate=True)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return mpimg.imread(io.BytesIO(data), format="png")


def expected_plots(res):
    """Every camera's quiver and coverage; a correlation matrix for every camera with an estimated
    parameter (not the reference camera with held intrinsics); the residual and per-frame plots; the
    star noise by brightness where results.json has the noise model."""
    per_cam = [f"plot-{k}-{c['id']}" for c in res["cameras"] for k in ("quiver", "coverage")]
    per_cam += [f"plot-correlation-{c['id']}" for c in res["cameras"] if np.any(np.diag(np.array(c["covariance"])) > 0)]
    noise = {"plot-vs-noise"} if any(c.get("noise_model") for c in res["cameras"]) else set()
    return set(per_cam) | noise | {"plot-histograms", "plot-vs-radius", "plot-vs-magnitude", "plot-vs-time",
                                   "plot-frame-rms"}


def results_of(out):
    return json.loads((out / "results.json").read_text())


def assert_plots_drawn(report: _Report, ids):
    assert set(report.figures) == ids, sorted(set(report.figures) ^ ids)
    for pid in ids:
        px = png_pixels(report.figures[pid])
        assert min(px.shape[:2]) >= MIN_PLOT_SIDE_PX, (pid, px.shape)
        rgb = np.round(px[..., :3].reshape(-1, 3) * 255).astype(np.int64)
        # drawn, not blank: many distinct colours and a good share of non-white pixels
        assert len(np.unique(rgb @ np.array([65536, 256, 1]))) > 20, pid
        assert np.mean(np.all(rgb > 250, axis=1)) < 0.97, pid


def test_report_has_every_plot_drawn(small):
    session, out = small
    report = parse_report(out / "report.html")
    assert_plots_drawn(report, expected_plots(results_of(out)))
    text = (out / "report.html").read_text()
    assert "src=\"http" not in text and "<script" not in text  # self-contained
    res = json.loads((out / "results.json").read_text())
    assert res["earth_orientation"]["source"] in text
    assert f"gtsam</th><td class=\"l\">{res['software_versions']['gtsam']}" in text  # the versions recorded


def _decimals(shown: str) -> int:
    return len(shown.split(".")[1]) if "." in shown else 0


def test_report_table_equals_results_json(small):
    """Every number of the parameter table: its data-value equals results.json exactly, and the shown
    text is that value rounded to the shown decimals (half a unit of the last digit)."""
    _, out = small
    res = json.loads((out / "results.json").read_text())
    cells = parse_report(out / "report.html").cells
    expected = {}
    for c in res["cameras"]:
        sd = np.sqrt(np.diag(np.array(c["covariance"]))[3:])
        y, s = c["ypr_deg"], c["ypr_sigma_arcsec"]
        for name, v in (("psi_deg", y[0]), ("theta_deg", y[1]), ("gamma_deg", y[2]), ("psi_sigma_arcsec", s[0]),
                        ("theta_sigma_arcsec", s[1]), ("gamma_sigma_arcsec", s[2]),
                        ("mapping_sigma_arcsec", c["mapping_sigma_arcsec"]), ("F_mm", c["focal_length_mm"]),
                        ("x0_px", c["principal_point_px"][0]), ("y0_px", c["principal_point_px"][1]),
                        ("k1", c["radial_distortion"][0]), ("k2", c["radial_distortion"][1]), ("F_sigma_mm", sd[0]),
                        ("x0_sigma_px", sd[1]), ("y0_sigma_px", sd[2]), ("k1_sigma", sd[3]), ("k2_sigma", sd[4]),
                        ("n_stars", c["n_stars"]), ("residual_rms_px", c["residual_rms_px"]),
                        ("residual_rms_before_px", c["residual_rms_before_px"])):
            expected[f"{c['id']}.{name}"] = float(v)
    assert set(cells) == set(expected)
    for key, v in expected.items():
        value, shown = cells[key]
        assert float(value) == v, key
        assert abs(float(shown) - v) <= 0.5 * 10 ** -_decimals(shown) * (1 + 1e-9), (key, shown, v)


def test_report_command_adds_the_study_figures(small, tmp_path):
    session, out = small
    out2 = shutil.copytree(out, tmp_path / "out")
    (out2 / "report.html").unlink()
    assert main(["study", str(session.path), "--calibration", str(out2 / "results.json"), "--quiet"]) == 0
    assert main(["report", str(out2), "--quiet"]) == 0
    report = parse_report(out2 / "report.html")
    assert_plots_drawn(report, expected_plots(results_of(out2)) | {"plot-figure2", "plot-figure3"})
    for name in ("figure2", "figure3"):
        embedded = base64.b64decode(report.figures[f"plot-{name}"].split(",", 1)[1])
        assert embedded == (out2 / "study" / f"{name}.png").read_bytes()


def test_report_errors_name_the_file(small, tmp_path, capsys):
    _, out = small
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 2
    assert f"{empty / 'results.json'}: not found" in capsys.readouterr().err
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(out / "results.json", partial)
    assert main(["report", str(partial)]) == 2
    err = capsys.readouterr().err
    assert f"{partial / 'residuals.csv'}: not found" in err and "re-run fgcal calibrate" in err
    (partial / "results.json").write_text('{"format": "something-else/2"}')
    assert main(["report", str(partial)]) == 2
    assert "key 'format': expected 'factorgraph-cal-results/1', got 'something-else/2'" in capsys.readouterr().err
    assert not (partial / "report.html").exists()


def test_no_report_flag(small, tmp_path):
    session, _ = small
    out = tmp_path / "out"
    assert main(["calibrate", str(session.path), "-o", str(out), "--no-report", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [".fgcal-output.json", "camchain.yaml", "log.txt", "residuals.csv",
                                                     "results.json", "summary.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing staged is left behind


def test_a_failed_run_leaves_no_recording_behind(small, tmp_path, capsys):
    """OUT is someone else's directory: the run fails before any work, and the --rrd recording outside OUT
    is never begun (not even the directory that would hold it)."""
    session, _ = small
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "precious.txt").write_text("keep me")
    elsewhere = tmp_path / "elsewhere"
    assert main(["calibrate", str(session.path), "-o", str(foreign), "--rrd", str(elsewhere / "x.rrd"),
                 "--no-report", "--quiet"]) == 2
    assert "is not an fgcal output" in capsys.readouterr().err
    assert [p.name for p in foreign.iterdir()] == ["precious.txt"]
    assert not elsewhere.exists()


# ----------------------------------------------------------------------------- the rerun recording


def read_rrd(path):
    """Per entity: rows, instances of its main component, time lines, and the frame/utc values seen."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    info = {"rows": defaultdict(int), "instances": defaultdict(int), "timelines": defaultdict(set),
            "static": set(), "frames": set(), "utc": set(), "columns": defaultdict(set)}
    main_column = {"Points2D:positions", "Points3D:positions", "Arrows2D:vectors", "Arrows3D:vectors",
                   "Scalars:scalars", "Transform3D:mat3x3", "EncodedImage:blob", "Boxes2D:half_sizes",
                   "LineStrips3D:strips", "TextDocument:text"}
    for chunk in reader.stream():
        e = chunk.entity_path
        if e.startswith("/__"):
            continue
        rb = chunk.to_record_batch()
        info["rows"][e] += chunk.num_rows
        info["timelines"][e] |= set(chunk.timeline_names)
        info["columns"][e] |= set(rb.schema.names)
        if chunk.is_static:
            info["static"].add(e)
        for name in set(rb.schema.names) & main_column:
            info["instances"][e] += sum(len(v) if isinstance(v, list) else 1 for v in rb.column(name).to_pylist()
                                        if v is not None)
        if "frame" in rb.schema.names:
            info["frames"] |= set(rb.column("frame").to_pylist())
            info["utc"] |= {np.datetime64(v, "ns") for v in rb.column("utc").cast("int64").to_pylist()}
    return reader, info


def _expected_entities(camera_ids, images: bool, outlier_cams=(), misidentified_cams=()):
    ents = {"/info", "/world/sphere", "/world/axes", "/world/stars", "/world/vf", "/attitude/psi_deg",
            "/attitude/theta_deg", "/attitude/gamma_deg"}
    for c in camera_ids:
        ents |= {f"/{c}/image/sensor", f"/{c}/image/detected", f"/{c}/image/predicted", f"/{c}/image/residuals",
                 f"/rms/{c}", f"/world/vf/{c}", f"/world/vf/{c}/boresight", f"/world/vf/{c}/stars"}
        if images:
            ents.add(f"/{c}/image")
    for c in outlier_cams:
        ents.add(f"/{c}/image/outliers")
    for c in misidentified_cams:
        ents.add(f"/{c}/image/misidentified")
    if outlier_cams:
        ents.add("/world/outliers")
    return ents


def assert_recording_matches(rrd, session, out, images: bool):
    res = json.loads((out / "results.json").read_text())
    t = read_residuals(out / "residuals.csv")
    reader, info = read_rrd(rrd)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1  # the default blueprint is embedded
    outlier_cams = sorted(set(t.camera[t.status == "outlier"].tolist()))
    misidentified_cams = sorted(set(t.camera[t.status == "misidentified"].tolist()))
    assert set(info["rows"]) == _expected_entities(session.camera_ids, images, outlier_cams, misidentified_cams)
    static = {"/info", "/world/sphere", "/world/axes"} | {f"/{c}/image/sensor" for c in session.camera_ids} | {
        f"/world/vf/{c}" for c in session.camera_ids} | {f"/world/vf/{c}/boresight" for c in session.camera_ids}
    assert info["static"] == static
    for e in set(info["rows"]) - static:
        assert info["timelines"][e] == {"frame", "utc"}, e  # no log_time / log_tick: only our two time lines
    frames = session.frames.frame.tolist()
    assert info["frames"] == set(frames)
    assert info["utc"] == {np.datetime64(v.rstrip("Z"), "ns") for v in session.frames.time_utc}
    n_cal = len(res["frames"])
    assert info["rows"]["/world/vf"] == n_cal and info["rows"]["/attitude/psi_deg"] == n_cal
    det = session.detections
    for c in session.camera_ids:
        mc = t.camera == c
        has = mc & np.isfinite(t.ex_px)
        assert info["instances"][f"/{c}/image/detected"] == int(np.sum(det.camera == c))  # identified or not
        assert info["instances"][f"/{c}/image/predicted"] == int(has.sum())
        assert info["instances"][f"/{c}/image/residuals"] == int(has.sum())
        assert info["instances"][f"/world/vf/{c}/stars"] == int(has.sum())
        assert info["rows"][f"/rms/{c}"] == len(np.unique(t.frame[mc & (t.status == "used")]))
        if c in outlier_cams:
            assert info["instances"][f"/{c}/image/outliers"] == int(np.sum(mc & (t.status == "outlier")))
        if c in misidentified_cams:
            assert info["instances"][f"/{c}/image/misidentified"] == int(np.sum(mc & (t.status == "misidentified")))
        if images:
            assert info["rows"][f"/{c}/image"] == sum(1 for k in session.images if k[0] == c)
    assert info["instances"]["/world/stars"] == len(t)
    # the embedded blueprint: one 2-D view per camera image, the 3-D sky and the two time series
    views = set()
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            kind = rb.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
            views.add((kind, rb.column("ViewBlueprint:space_origin").to_pylist()[0][0]))
    assert views == {("2D", f"/{c}/image") for c in session.camera_ids} | {
        ("3D", "/world"), ("TimeSeries", "/rms"), ("TimeSeries", "/attitude")}
    # and rerun itself can load and interpret every chunk
    from factorgraph_cal.inspection.viz import rerun_command

    check = subprocess.run(rerun_command() + ["rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert check.returncode == 0 and "verified without error" in check.stdout + check.stderr, check.stderr[-2000:]


def test_recording_of_a_session_without_images(small):
    session, out = small
    assert not session.images
    assert_recording_matches(out / "session.rrd", session, out, images=False)


def test_recording_and_report_of_a_session_with_images(with_images):
    session, out, rrd = with_images
    assert session.images and rrd.is_file() and not (out / "img.rrd").exists()
    assert_recording_matches(rrd, session, out, images=True)
    # the logged frames are the session's images, not transposed: the detected points (logged at
    # raster + 0.5, rerun's pixel centres) sit on bright pixels of the decoded JPEG
    import cv2
    from rerun.chunk import RrdReader

    blobs = {}
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == "/cam1/image":
            rb = chunk.to_record_batch()
            for f, blob in zip(rb.column("frame").to_pylist(), rb.column("EncodedImage:blob").to_pylist()):
                blobs[f] = bytes(blob[0])
    det = session.detections
    for f, blob in blobs.items():
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_GRAYSCALE)
        m = (det.frame == f) & (det.camera == "cam1")
        assert img.shape == (session.camera("cam1").height_px, session.camera("cam1").width_px)
        at_stars = img[np.floor(det.y_px[m] + 0.5).astype(int), np.floor(det.x_px[m] + 0.5).astype(int)]
        # the stretch maps the sky background (the median) far below the stars' peaks
        assert np.median(at_stars) > np.median(img) + 40, (np.median(at_stars), np.median(img))
    report = parse_report(out / "report.html")
    assert_plots_drawn(report, expected_plots(results_of(out)))


# ----------------------------------------------------------------------------- fgcal view


def test_view_errors_name_the_file(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    assert f"{tmp_path / 'session.rrd'}: not found; record one with fgcal calibrate" in capsys.readouterr().err
    bad = tmp_path / "x.rrd"
    bad.write_text("not a recording")
    assert main(["view", str(bad)]) == 2
    assert "not a rerun recording" in capsys.readouterr().err


def test_view_opens_the_native_viewer_where_there_is_a_display(small, monkeypatch, capsys):
    """With a display the rerun viewer of this environment is started on the recording (the call is
    intercepted: no window in CI)."""
    from factorgraph_cal.inspection import viz

    _, out = small
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(viz.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    assert main(["view", str(out)]) == 0
    assert calls == [viz.rerun_command() + [str(out / "session.rrd")]]
    assert "opening" in capsys.readouterr().out


def test_view_serves_on_localhost_without_a_display(small):
    """No DISPLAY: fgcal view serves the recording and prints the address; the web viewer answers there."""
    _, out = small
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen([sys.executable, "-m", "factorgraph_cal", "view", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, start_new_session=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"open (http://127\.0\.0\.1:(\d+)/\?url=\S+)", line)
        assert m, line
        deadline, status = time.monotonic() + 30, None
        while time.monotonic() < deadline and status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{m.group(2)}/", timeout=2) as r:
                    status = r.status
            except OSError:
                time.sleep(0.3)
        assert status == 200
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # the group of the process we started: fgcal and its server
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
