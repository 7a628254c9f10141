"""Nothing lost, nothing written where it does not belong (issue 16): output ownership, paths built from
input, locks, the crash-safe commit, outputs checked before any work, and one-line errors for the file
system's failures."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import helpers
from factorgraph_cal.io import atomic, outputs
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.io.atomic import OutputPathError, safe_relpath
from factorgraph_cal.io.outputs import JOURNAL, LOCK, MANIFEST, OutputDir
from factorgraph_cal.cli import main
from helpers import tree


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("fgcal: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 12-frame simulated session (≈ 700 stars, about a second to calibrate)."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    return sim.write_simulation(sim.simulate(cfg, seed=7), tmp_path_factory.mktemp("tiny") / "s")


@pytest.fixture
def no_work(monkeypatch):
    """Any calibration, detection or simulation that starts fails the test: the output is checked first."""
    def boom(*a, **k):
        raise AssertionError("work started before the output was checked")

    import factorgraph_cal.estimation.calibrate as calmod
    import factorgraph_cal.images.identify as idmod

    monkeypatch.setattr(calmod, "calibrate", boom)
    monkeypatch.setattr(idmod, "detect_session", boom)
    monkeypatch.setattr(sim, "simulate", boom)


# ============================================================================ 1. ownership


def test_a_folder_that_is_not_ours_is_refused_before_any_work(tiny, tmp_path, capsys, no_work):
    """The review's case: a folder holding someone's results.json and src/ is refused by every command
    that writes a directory, before any work, and is left byte-identical."""
    proj = tmp_path / "proj"
    (proj / "src").mkdir(parents=True)
    (proj / "results.json").write_text('{"accuracy":0.93}')
    (proj / "study.csv").write_text("a,b\n")
    (proj / "src" / "train.py").write_text("x\n")
    before = tree(proj)
    for argv in (["calibrate", str(tiny), "-o", str(proj)],
                 ["detect", str(helpers.SAMPLE_IMAGES), "-o", str(proj)],
                 ["simulate", str(proj)],
                 ["batch", str(tiny), "-o", str(proj)],
                 ["montecarlo", "--runs", "2", "-o", str(proj)]):
        assert main(argv) == 2, argv
        line = one_error_line(capsys.readouterr().err)
        assert str(proj) in line and "not an fgcal output" in line, line
        assert tree(proj) == before


def test_study_refuses_a_foreign_folder(tiny, tmp_path, capsys):
    cal = tmp_path / "cal"
    assert main(["calibrate", str(tiny), "-o", str(cal), "--no-report", "--quiet"]) == 0
    work = tmp_path / "work"
    work.mkdir()
    (work / "study.csv").write_text("mine\n")
    (work / "thesis.tex").write_text("\\begin{document}\n")
    before = tree(work)
    assert main(["study", str(tiny), "--calibration", str(cal / "results.json"), "-o", str(work)]) == 2
    assert "not an fgcal output" in one_error_line(capsys.readouterr().err)
    assert tree(work) == before


def test_a_rerun_replaces_only_its_own_files(tiny, tmp_path, capsys):
    """What the user or other commands put into a calibration output survives a re-run; our earlier
    files that the new run does not write (report.html, the recording) go, and the run says what it kept."""
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--rrd", str(out / "s.rrd"), "--quiet"]) == 0
    assert main(["attitude", str(tiny), "--calibration", str(out / "results.json")]) == 0
    assert main(["study", str(tiny), "--calibration", str(out / "results.json"), "--quiet"]) == 0
    (out / "NOTES.txt").write_text("mount re-shimmed on 12 Dec\n")
    kept = {k: v for k, v in tree(out).items() if k.split("/")[0] in ("attitude.csv", "study", "NOTES.txt")}
    assert {"attitude.csv", "study/study.csv", "study/figure3.png", "NOTES.txt"} <= set(kept)
    capsys.readouterr()
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "kept what is not this output's (NOTES.txt, attitude.csv, study/)" in err
    after = tree(out)
    assert {k: after.get(k) for k in kept} == kept
    assert not (out / "report.html").exists() and not (out / "s.rrd").exists()
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["kind"] == "calibration"
    assert set(manifest["files"]) == {"results.json", "summary.txt", "camchain.yaml", "log.txt", "residuals.csv"}


def test_a_file_we_wrote_and_the_user_changed_is_not_overwritten(tiny, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    (out / "summary.txt").write_text("my annotated summary\n")
    before = tree(out)
    import factorgraph_cal.estimation.calibrate as calmod

    monkeypatch.setattr(calmod, "calibrate", lambda *a, **k: pytest.fail("calibrated before the check"))
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "summary.txt: changed since fgcal wrote it" in line
    assert tree(out) == before


def test_an_output_of_another_kind_is_refused(tiny, tmp_path, capsys):
    cal = tmp_path / "cal"
    assert main(["calibrate", str(tiny), "-o", str(cal), "--no-report", "--quiet"]) == 0
    before = tree(cal)
    assert main(["simulate", str(cal)]) == 2
    assert "is an fgcal calibration output, not a session output" in one_error_line(capsys.readouterr().err)
    assert main(["study", str(tiny), "--calibration", str(cal / "results.json"), "-o", str(cal)]) == 2
    capsys.readouterr()
    assert tree(cal) == before


def test_simulate_replaces_its_own_session_and_keeps_the_rest(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[scene]\nmag_limit = 4.0\n[[position]]\nheading_deg = 0\ntilt_deg = 0\nduration_s = 24\n')
    s = tmp_path / "s"
    assert main(["simulate", str(s), "--config", str(cfg), "--seed", "1", "--quiet"]) == 0
    (s / "README.txt").write_text("night of 3 Oct\n")
    first = json.loads((s / MANIFEST).read_text())["files"]
    assert main(["simulate", str(s), "--config", str(cfg), "--seed", "2"]) == 0
    assert "kept what is not this output's (README.txt)" in capsys.readouterr().err
    assert (s / "README.txt").read_text() == "night of 3 Oct\n"
    second = json.loads((s / MANIFEST).read_text())["files"]
    assert set(first) == set(second) and first["detections.csv"] != second["detections.csv"]


# ============================================================================ 2. paths from input


@pytest.mark.parametrize("rel", ["/etc/passwd", "../x", "a/../../x", "a//b", ".", "a\\b", "x\0y", "",
                                 ".fgcal-output.json", ".fgcal.lock", "a/" + "n" * 300])
def test_names_that_would_leave_the_output_are_refused(rel):
    with pytest.raises(OutputPathError):
        safe_relpath(rel)


def test_names_inside_the_output_are_accepted():
    assert str(safe_relpath("images/cam1/000000.fits")) == "images/cam1/000000.fits"
    assert str(safe_relpath(".hidden-but-not-ours")) == ".hidden-but-not-ours"


@pytest.mark.parametrize("cam_id", ["/abs/path", "../../x", "a/b", ".."])
def test_a_camera_id_from_a_simulate_config_never_becomes_a_path(tmp_path, capsys, cam_id):
    """The review wrote images outside the output through a camera id; the id is refused before
    anything is simulated or written, and nothing appears anywhere under tmp_path but the config."""
    victim_root = tmp_path / "work"
    victim_root.mkdir()
    cfg = victim_root / "c.toml"
    text = (Path(sim.__file__).parent / "presets" / "images.toml").read_text()
    first = text.index('id = "')
    end = text.index('"', first + 6)
    cfg.write_text(text[:first] + f"id = {json.dumps(cam_id)}" + text[end + 1:])
    before = tree(tmp_path)
    assert main(["simulate", str(victim_root / "out"), "--preset", "images", "--config", str(cfg), "--images"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "id" in line
    assert tree(tmp_path) == before


def test_a_link_inside_the_output_is_never_written_through(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    out = tmp_path / "out"
    with OutputDir(out, "session") as od:
        od.write("images/cam1/000000.fits", b"first")
        od.commit()
    os.remove(out / "images" / "cam1" / "000000.fits")
    os.rmdir(out / "images" / "cam1")
    os.symlink(outside, out / "images" / "cam1")
    with pytest.raises(OutputPathError, match="symbolic link"):
        with OutputDir(out, "session") as od:
            od.write("images/cam1/000000.fits", b"second")
            od.commit()
    assert list(outside.iterdir()) == []
    assert not any(p.name.startswith(".fgcal-stage") for p in out.iterdir())


# ============================================================================ 3. locks


@pytest.mark.parametrize("lock_name", [LOCK, ".fgcal-batch.lock"])
def test_a_lock_that_is_a_link_is_never_followed(tiny, tmp_path, capsys, lock_name):
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    bt = tmp_path / "bt"
    bt.mkdir()
    os.symlink(victim, bt / lock_name)
    assert main(["batch", str(tiny), "-o", str(bt), "--quiet"]) == 2
    one_error_line(capsys.readouterr().err)
    assert victim.read_text() == "precious\n"
    assert os.path.islink(bt / lock_name)


def test_a_second_run_into_a_busy_output_gets_one_line(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    with OutputDir(out, "calibration"):  # another run holds it (flock is per open file)
        assert main(["calibrate", str(tiny), "-o", str(out), "--quiet"]) == 2
        line = one_error_line(capsys.readouterr().err)
        assert f"pid {os.getpid()}" in line and "another fgcal run is writing into it" in line
    assert not out.exists()  # the holder wrote nothing: the directory it made is gone


def test_a_lock_left_by_a_killed_run_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK).write_text('{"pid": 999999, "host": "h", "started_utc": "2026-12-17T00:00:00Z"}')
    said = []
    with OutputDir(out, "study", say=said.append) as od:
        od.write("study.csv", "x\n")
        od.commit()
    assert any("taking over its lock" in m for m in said)
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "study.csv"]


def test_two_concurrent_calibrations_one_wins_whole(tiny, tmp_path):
    """Two real processes into one output: one exits 0 with a whole output, the other gets one line (or,
    if the first was done before the second started, both finish and the output is whole)."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "factorgraph_cal", "calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    for rc, err in results:
        if rc == 2:
            assert "another fgcal run is writing into it" in one_error_line(err)
    same, missing, changed = outputs.verify_files(out, outputs.read_manifest(out)["files"])
    assert not missing and not changed and "results.json" in same
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [MANIFEST]


# ============================================================================ 4. manifests name only our files


def test_skip_done_never_reads_what_batch_json_names_outside(tiny, tmp_path, capsys):
    bt = tmp_path / "bt"
    assert main(["batch", str(tiny), "-o", str(bt), "--quiet"]) == 0
    marker = bt / "s" / "batch.json"
    m = json.loads(marker.read_text())
    for name in ("/dev/zero", "/etc/shadow", "../../../etc/passwd"):
        m["files"][name] = "0" * 64
    marker.write_text(json.dumps(m))
    capsys.readouterr()
    # the marker changed since it was written: refused by its hash before anything it names is opened
    t0 = time.perf_counter()
    assert main(["batch", str(tiny), "-o", str(bt), "--skip-done"]) == 2
    assert time.perf_counter() - t0 < 60
    assert "batch.json: changed since fgcal wrote it" in one_error_line(capsys.readouterr().err)


def test_a_manifest_naming_a_path_outside_is_damaged(tmp_path):
    out = tmp_path / "out"
    with OutputDir(out, "calibration") as od:
        od.write("results.json", "{}")
        od.commit()
    m = json.loads((out / MANIFEST).read_text())
    m["files"]["/dev/zero"] = "0" * 64
    (out / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(OutputPathError, match="damaged fgcal manifest"):
        OutputDir(out, "calibration").__enter__()
    from factorgraph_cal.runs.batch import check_complete

    ok, why = check_complete(out, "", None)
    assert not ok and "damaged fgcal manifest" in why


def test_reading_a_device_or_a_link_as_our_file_is_refused(tmp_path):
    os.symlink("/etc/hostname", tmp_path / "link")
    for p in ("/dev/zero", tmp_path / "link"):
        with pytest.raises(OSError):
            atomic.read_regular_file(p, 1 << 20)
        with pytest.raises(OSError):
            atomic.sha256_file(p)


# ============================================================================ 5. the commit is crash-safe


WRITER = textwrap.dedent("""
    import sys
    from factorgraph_cal.io.outputs import OutputDir
    out = sys.argv[1]
    g = 0
    while True:
        g += 1
        with OutputDir(out, "study") as od:
            for k in range(40):
                od.write(f"part/{k:02d}.txt", f"generation {g}\\n" * 50)
            if g % 2:
                od.write("odd.txt", f"generation {g}\\n")
            od.commit()
""")


def _generations(out: Path) -> set:
    return {p.read_text().splitlines()[0] for p in out.rglob("*.txt")}


def test_sigkill_at_any_moment_leaves_one_whole_generation(tmp_path):
    """A writer replaces a 41-file output over and over and is SIGKILLed at 12 moments: each time the
    next claim (which completes or removes what the killed run left, and says so) finds every file of
    its manifest as written and all from one generation, nothing staged, no journal, no lock."""
    out = tmp_path / "out"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    recovered = 0
    for k in range(12):
        p = subprocess.Popen([sys.executable, str(script), str(out)], stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while not (out / MANIFEST).exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05 + 0.037 * k)
        p.send_signal(signal.SIGKILL)
        p.wait()
        said = []
        with OutputDir(out, "study", say=said.append) as od:
            same, missing, changed = outputs.verify_files(out, od.previous)
            assert not missing and not changed
            assert set(od.previous) >= {f"part/{j:02d}.txt" for j in range(40)}
            assert len(_generations(out)) == 1, _generations(out)
            g = int(next(iter(_generations(out))).split()[1])
            assert ("odd.txt" in od.previous) == bool(g % 2) == (out / "odd.txt").exists()
        recovered += bool(said)
        assert sorted(x.name for x in out.iterdir()) == sorted({MANIFEST, "part"} | ({"odd.txt"} if g % 2 else set()))
    assert recovered >= 1  # at least one kill landed inside a run (staging or commit), and it was cleaned up


@pytest.mark.parametrize("fail_at", range(1, 6))  # the journal, a, b, d, the manifest
def test_an_interruption_inside_the_commit_is_rolled_forward(tmp_path, monkeypatch, fail_at):
    """KeyboardInterrupt (SIGTERM) at the k-th rename of a commit: before the journal the previous output
    is whole; after it, the new one is, completed on the way out or by the next run."""
    out = tmp_path / "out"
    with OutputDir(out, "study") as od:
        for name in ("a.txt", "b.txt", "c.txt"):
            od.write(name, "old " + name)
        od.commit()
    real = os.replace
    calls = [0]

    def flaky(src, dst):
        calls[0] += 1
        if calls[0] == fail_at:
            raise KeyboardInterrupt
        return real(src, dst)

    with pytest.raises(KeyboardInterrupt):
        with OutputDir(out, "study") as od:
            for name in ("a.txt", "b.txt", "d.txt"):
                od.write(name, "new " + name)
            monkeypatch.setattr(os, "replace", flaky)
            od.commit()
            pytest.fail("the interruption did not happen inside the commit")
    monkeypatch.setattr(os, "replace", real)
    with OutputDir(out, "study") as od:
        names = sorted(od.previous)
    contents = {n: (out / n).read_text() for n in names}
    assert contents in ({"a.txt": "old a.txt", "b.txt": "old b.txt", "c.txt": "old c.txt"},
                        {"a.txt": "new a.txt", "b.txt": "new b.txt", "d.txt": "new d.txt"}), contents
    assert sorted(p.name for p in out.iterdir()) == sorted(names + [MANIFEST])


def test_readers_refuse_an_output_whose_commit_was_interrupted(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    (out / JOURNAL).write_text("{}")
    assert main(["attitude", str(tiny), "--calibration", str(out / "results.json")]) == 2
    assert "was interrupted while replacing" in one_error_line(capsys.readouterr().err)


def test_sigterm_in_the_commit_of_a_real_calibration(tiny, tmp_path):
    """A real fgcal calibrate into an existing output, SIGTERMed at 6 moments around its end: the output
    is afterwards either the previous one or the new one, whole, with nothing staged."""
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    t0 = time.perf_counter()
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    run_s = time.perf_counter() - t0 + 2.0  # + the interpreter's imports
    for frac in (0.5, 0.7, 0.8, 0.9, 1.0, 1.1):
        p = subprocess.Popen([sys.executable, "-m", "factorgraph_cal", "calibrate", str(tiny), "-o", str(out),
                              "--no-report", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(run_s * frac)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=120)
        assert p.returncode in (0, 130, -signal.SIGTERM), err
        assert "Traceback" not in err
        m = outputs.read_manifest(out)
        same, missing, changed = outputs.verify_files(out, m["files"])
        assert not missing and not changed and len(same) == 5
        assert sorted(x.name for x in out.iterdir() if x.name.startswith(".")) == [MANIFEST]


# ============================================================================ 6. outputs are checked first


def test_an_unwritable_rrd_folder_is_refused_before_calibrating(tiny, tmp_path, capsys, no_work):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["calibrate", str(tiny), "-o", str(tmp_path / "out"), "--rrd", str(blocker / "r.rrd")]) == 2
    one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_an_rrd_over_someone_elses_file_is_refused(tiny, tmp_path, capsys, no_work):
    thesis = tmp_path / "thesis.rrd"
    thesis.write_text("not a recording\n")
    assert main(["calibrate", str(tiny), "-o", str(tmp_path / "out"), "--rrd", str(thesis)]) == 2
    assert "is not an fgcal rerun recording" in one_error_line(capsys.readouterr().err)
    assert thesis.read_text() == "not a recording\n"


def test_attitude_refuses_to_overwrite_a_foreign_csv(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    mine = tmp_path / "mine.csv"
    mine.write_text("a,b\n1,2\n")
    assert main(["attitude", str(tiny), "--calibration", str(out / "results.json"), "-o", str(mine)]) == 2
    assert "is not an fgcal attitude CSV" in one_error_line(capsys.readouterr().err)
    assert mine.read_text() == "a,b\n1,2\n"
    assert main(["attitude", str(tiny), "--calibration", str(out / "results.json"), "-o", str(out / "a.csv")]) == 0
    assert main(["attitude", str(tiny), "--calibration", str(out / "results.json"), "-o", str(out / "a.csv")]) == 0


# ============================================================================ 7. the file system's failures: one line


def test_a_read_only_file_system_is_one_line(tiny, tmp_path, capsys):
    """A real read-only tmpfs where this machine lets root mount one (Linux CI does); every command that
    writes gets exit 2 and one line naming the path."""
    ro = tmp_path / "ro"
    ro.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "none", str(ro)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {r.stderr.decode().strip()}")
    try:
        cal = tmp_path / "cal"
        assert main(["calibrate", str(tiny), "-o", str(cal), "--no-report", "--quiet"]) == 0
        for argv in (["calibrate", str(tiny), "-o", str(ro / "out")],
                     ["calibrate", str(tiny), "-o", str(tmp_path / "o2"), "--rrd", str(ro / "x.rrd")],
                     ["attitude", str(tiny), "--calibration", str(cal / "results.json"), "-o", str(ro / "a.csv")],
                     ["study", str(tiny), "--calibration", str(cal / "results.json"), "-o", str(ro / "st")],
                     ["batch", str(tiny), "-o", str(ro / "bt")],
                     ["simulate", str(ro / "s")],
                     ["montecarlo", "--runs", "2", "-o", str(ro / "mc")],
                     ["detect", str(helpers.SAMPLE_IMAGES), "-o", str(ro / "d")]):
            assert main(argv) == 2, argv
            line = one_error_line(capsys.readouterr().err)
            assert "read-only file system" in line and str(ro) in line, line
        assert not (tmp_path / "o2").exists()
    finally:
        subprocess.run(["umount", str(ro)], check=True)


def test_a_full_disk_mid_write_keeps_the_previous_output(tiny, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 0
    before = tree(out)
    real_write = os.write
    written = [0]

    def full(fd, data):
        written[0] += len(data)
        if written[0] > 200_000:  # past results.json, inside residuals.csv
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(atomic.os, "write", full)
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 2
    assert "no space left on device" in one_error_line(capsys.readouterr().err).lower()
    monkeypatch.undo()
    assert tree(out) == before


def test_output_dot_is_the_current_directory(tiny, tmp_path, capsys, monkeypatch):
    work = tmp_path / "w"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["calibrate", str(tiny), "-o", ".", "--no-report", "--quiet"]) == 0
    assert main(["calibrate", str(tiny), "-o", ".", "--no-report", "--quiet"]) == 0
    assert sorted(p.name for p in work.iterdir() if p.name.startswith(".")) == [MANIFEST]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]  # nothing beside it (no ..XXXX.old)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "x").write_text("x")
    monkeypatch.chdir(tmp_path / "foreign")
    assert main(["calibrate", str(tiny), "-o", "."]) == 2
    assert "not an fgcal output" in one_error_line(capsys.readouterr().err)


# ============================================================================ 8. and 9.


def test_a_misspelt_set_key_is_an_error(tmp_path, capsys):
    assert main(["montecarlo", "--runs", "2", "--set", "noise.wrong_id_fracton=0.5", "-o", str(tmp_path / "m")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "unknown key 'wrong_id_fracton' in 'noise'" in line and "wrong_id_fraction" in line
    assert main(["montecarlo", "--runs", "2", "--set", "nosie.x=1", "-o", str(tmp_path / "m")]) == 2
    assert "unknown key 'nosie' at the top level" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "m").exists()


def test_info_never_prints_terminal_escapes_from_a_session(tmp_path, capsys):
    import shutil

    s = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    toml = (s / "session.toml").read_text()
    (s / "session.toml").write_text(toml.replace('name = "small-test-session"',
                                                 'name = "evil\\u001b]0;pwned\\u0007\\u001b[2J"'))
    assert main(["info", str(s)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out
    assert "evil\\x1b]0;pwned\\x07\\x1b[2J" in out


def test_a_hand_edited_montecarlo_run_is_refused_or_redone(tmp_path, capsys):
    """The review's `"nees": "big"` in a run file: refused by its hash (one line); with the manifest
    edited to match, the run's numbers are checked and the run is done again instead of a traceback."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('[scene]\nmag_limit = 5.5\n[[position]]\nheading_deg = 0\ntilt_deg = 10\nduration_s = 36\n'
                   '[[position]]\nheading_deg = 120\ntilt_deg = 10\nduration_s = 36\n')
    m = tmp_path / "m"
    base = ["montecarlo", "--config", str(cfg), "--runs", "2", "--jobs", "1", "-o", str(m)]
    assert main(base + ["--quiet"]) in (0, 1)
    run = m / "runs" / "seed-001000.json"
    r = json.loads(run.read_text())
    assert r["status"] == "ok"
    r["joint"]["nees"] = "big"
    run.write_text(json.dumps(r))
    capsys.readouterr()
    assert main(base + ["--skip-done", "--quiet"]) == 2
    assert "seed-001000.json: changed since fgcal wrote it" in one_error_line(capsys.readouterr().err)
    manifest = json.loads((m / MANIFEST).read_text())
    manifest["files"]["runs/seed-001000.json"] = hashlib.sha256(run.read_bytes()).hexdigest()
    (m / MANIFEST).write_text(json.dumps(manifest))
    assert main(base + ["--skip-done"]) in (0, 1)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "1 of 2 runs already done" in err
    assert isinstance(json.loads(run.read_text())["joint"]["nees"], float)


def test_sigterm_while_taking_the_lock_strands_no_lock(tmp_path, monkeypatch):
    """The property test found a SIGTERM landing between the lock's creation and its holding: the lock
    file stayed behind (in a folder that was not even ours). Signals now wait while the lock is taken —
    also with other threads running, which a signal mask would not cover — and a foreign folder is
    refused before any lock is written into it."""
    from factorgraph_cal.io import outputs as outputs_mod

    def interrupt(*a):
        raise KeyboardInterrupt

    import threading

    threading.Thread(target=time.sleep, args=(2.0,), daemon=True).start()  # fgcal has threads too
    previous = signal.signal(signal.SIGTERM, interrupt)  # as fgcal's main turns SIGTERM into Ctrl-C
    real_flock = outputs_mod.fcntl.flock

    def flock_then_term(fd, op):
        os.kill(os.getpid(), signal.SIGTERM)
        return real_flock(fd, op)

    try:
        monkeypatch.setattr(outputs_mod.fcntl, "flock", flock_then_term)
        out = tmp_path / "out"
        out.mkdir()
        with pytest.raises(KeyboardInterrupt):
            with OutputDir(out, "study"):
                pytest.fail("the interrupt did not arrive")
        assert list(out.iterdir()) == []
        foreign = tmp_path / "foreign"
        foreign.mkdir()
        (foreign / "mine.txt").write_text("x")
        with pytest.raises(OutputPathError, match="not an fgcal output"):
            OutputDir(foreign, "session").__enter__()
        assert [p.name for p in foreign.iterdir()] == ["mine.txt"]
    finally:
        signal.signal(signal.SIGTERM, previous)


KILLED_IN_THE_COMMIT = """
import os, signal, sys
real = os.replace
def replace(src, dst):  # SIGKILL right after the first file of a decided commit is in place
    real(src, dst)
    if os.path.exists(os.path.join(os.path.dirname(str(dst)), ".fgcal-commit.json")) and \\
            not str(dst).endswith(".fgcal-commit.json"):
        os.kill(os.getpid(), signal.SIGKILL)
os.replace = replace
from factorgraph_cal.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_session_whose_commit_was_killed_is_refused_by_its_readers(tmp_path, capsys):
    """Issue 30 item 6: fgcal simulate SIGKILLed inside its commit over an earlier session leaves a mix of
    the two seeds; info and calibrate refuse it (one line naming the folder and what to do) until the next
    run into it completes the commit."""
    cfg = tmp_path / "short.toml"
    cfg.write_text("[[position]]\nheading_deg = 30.0\ntilt_deg = 20.0\nduration_s = 40.0\n")
    s = tmp_path / "S"
    args = ["simulate", str(s), "--config", str(cfg), "--quiet"]
    assert main(args + ["--seed", "1"]) == 0
    script = tmp_path / "killed.py"
    script.write_text(KILLED_IN_THE_COMMIT)
    p = subprocess.run([sys.executable, str(script), *args, "--seed", "2"], capture_output=True, timeout=300)
    assert p.returncode == -signal.SIGKILL and (s / JOURNAL).exists()
    capsys.readouterr()
    for argv in (["info", str(s)], ["calibrate", str(s), "-o", str(tmp_path / "cal"), "--quiet"]):
        assert main(argv) == 2
        line = one_error_line(capsys.readouterr().err)
        assert str(s) in line and "interrupted while replacing this session" in line and "fgcal simulate" in line
    assert not (tmp_path / "cal").exists()
    assert main(args + ["--seed", "2"]) == 0  # completes the commit, then writes seed 2 whole
    assert not (s / JOURNAL).exists() and main(["info", str(s)]) == 0


def test_a_full_disk_names_the_file_or_the_output(tiny, tmp_path, capsys, monkeypatch):
    """Issue 30 item 9: ENOSPC in os.write names the staged file being written; one that the OS raises
    without a file inside an output names the output."""
    out = tmp_path / "out"
    real_write = os.write

    def full(fd, data):
        if len(data) > 100_000:  # residuals.csv, not the lock's few bytes
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(atomic.os, "write", full)
    assert main(["calibrate", str(tiny), "-o", str(out), "--no-report", "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"fgcal: error: {out}/{outputs.STAGE_PREFIX}") and "no space left on device" in line
    monkeypatch.undo()
    with pytest.raises(OSError) as caught:
        with OutputDir(tmp_path / "o2", "study") as od:
            od.write("a.txt", "x")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert caught.value.filename == str(tmp_path / "o2") and not (tmp_path / "o2").exists()
