"""fgcal batch: both engines alike, a failing session reported, resumable after a kill."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from factorgraph_cal.runs import batch
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.estimation.calibrate import Options
from factorgraph_cal.cli import main

OUTPUT_FILES = ("results.json", "summary.txt", "camchain.yaml", "log.txt", "batch.json")


def tiny_paper():
    """The paper preset with 36-s positions: 12 frames, ≈ 700 stars, about a second to calibrate."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    return cfg


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("sessions")
    cfg = tiny_paper()
    paths = {}
    for seed in (1, 2, 3):
        paths[f"s{seed}"] = sim.write_simulation(sim.simulate(cfg, seed=seed), root / f"s{seed}")
    bad = root / "bad"
    shutil.copytree(paths["s1"], bad)
    lines = (bad / "detections.csv").read_text().splitlines()
    lines[1] = lines[1].replace(",cam1,", ",cam9,", 1)  # data row 1 names an undefined camera
    (bad / "detections.csv").write_text("\n".join(lines) + "\n")
    paths["bad"] = bad
    return paths


def _results_without_time(path: Path) -> dict:
    res = json.loads(path.read_text())
    res.pop("seconds")  # wall time: the one thing that may differ between two runs
    return res


@pytest.fixture(scope="module")
def both_engines(sessions, tmp_path_factory):
    """One batch of (s1, bad, s2) per engine, two workers each."""
    root = tmp_path_factory.mktemp("batch")
    runs = {}
    for engine in ("local", "dask"):
        out = root / engine
        argv = ["batch", str(sessions["s1"]), str(sessions["bad"]), str(sessions["s2"]), "-o", str(out),
                "--jobs", "2", "--engine", engine, "--quiet"]
        rc = main(argv)
        runs[engine] = (rc, out)
    return runs


def test_both_engines_identical_results_and_failure_reported(both_engines, sessions, capsys):
    for engine, (rc, out) in both_engines.items():
        assert rc == 1, engine  # one session failed
        assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["batch.csv", "s1", "s2"]
        for name in ("s1", "s2"):
            ok, why = batch.check_complete(out / name, batch.session_fingerprint(sessions[name]), Options())
            assert ok, (engine, name, why)
        rows = (out / "batch.csv").read_text().splitlines()
        bad = [r for r in rows if r.startswith("bad,")]
        assert len(bad) == 1 and ",failed," in bad[0]
        assert "detections.csv row 1 (line 2) column 'camera'" in bad[0] and "cam9" in bad[0]
        assert sum(r.startswith("s1,ok,") for r in rows) == 3  # one line per camera
    (_, local), (_, dask) = both_engines["local"], both_engines["dask"]
    for name in ("s1", "s2"):
        # the same numbers to the last bit: both engines run one single-threaded job per process
        assert _results_without_time(local / name / "results.json") == _results_without_time(dask / name /
                                                                                             "results.json")
        for f in ("summary.txt", "camchain.yaml", "log.txt"):
            assert (local / name / f).read_bytes() == (dask / name / f).read_bytes(), (name, f)


def test_closing_table_lists_every_session(sessions, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(sessions["bad"]), "-o", str(out), "--jobs", "1"]) == 1
    captured = capsys.readouterr()
    assert "bad: FAILED: " in captured.err  # progress line as it finished
    table = captured.out.splitlines()
    assert table[0].split()[:4] == ["session", "status", "σ0", "time"]
    assert table[1].split()[:2] == ["bad", "FAILED"]
    assert "1 sessions: 0 calibrated, 0 skipped (complete), 1 failed" in captured.out


def _snapshot(d: Path) -> dict:
    return {f.name: (f.read_bytes(), f.stat().st_mtime_ns, f.stat().st_ino) for f in sorted(d.iterdir())}


def test_killed_batch_resumes_with_skip_done(sessions, tmp_path, capsys):
    out = tmp_path / "out"
    names = ("s1", "s2", "s3")
    argv = [sys.executable, "-m", "factorgraph_cal", "batch", *(str(sessions[n]) for n in names), "-o", str(out),
            "--jobs", "1", "--quiet"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 300
    try:
        # a complete output (its commit rolled forward), not merely its batch.json renamed into place: the
        # kill may land between the two, and that output is then redone, not skipped
        fps = {n: batch.session_fingerprint(sessions[n]) for n in names}
        while not any((out / n / "batch.json").exists() and batch.check_complete(out / n, fps[n], Options())[0]
                      for n in names):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no session finished within 300 s"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the batch and its worker, as a power cut would
        proc.wait()
    done = [n for n in names if batch.check_complete(out / n, batch.session_fingerprint(sessions[n]), Options())[0]]
    assert 1 <= len(done) < len(names), f"killed too late to test resumption: {done} complete"
    before = {n: _snapshot(out / n) for n in done}

    assert main(["batch", *(str(sessions[n]) for n in names), "-o", str(out), "--jobs", "1", "--skip-done"]) == 0
    captured = capsys.readouterr()
    for n in names:
        ok, why = batch.check_complete(out / n, batch.session_fingerprint(sessions[n]), Options())
        assert ok, (n, why)
        status = "skipped" if n in done else "ok"
        assert any(line.split()[:2] == [n, status] for line in captured.out.splitlines()), captured.out
    for n in done:
        assert _snapshot(out / n) == before[n], f"{n} was rewritten"  # same bytes, mtimes and inodes
    assert not [p.name for p in out.iterdir() if p.name.endswith((".tmp", ".old"))]  # staging of the kill removed


def test_skip_done_verifies_the_marker(both_engines, sessions, tmp_path):
    src = both_engines["local"][1] / "s1"
    fp = batch.session_fingerprint(sessions["s1"])
    out = tmp_path / "s1"
    shutil.copytree(src, out)
    assert batch.check_complete(out, fp, Options()) == (True, "complete")
    assert not batch.check_complete(out, fp, Options(model="paper"))[0]  # other options: redo
    assert not batch.check_complete(out, "0" * 64, Options())[0]  # the session changed: redo
    data = (out / "results.json").read_bytes()
    (out / "results.json").write_bytes(data[: len(data) // 2])  # truncated
    ok, why = batch.check_complete(out, fp, Options())
    assert not ok and "results.json: missing or changed since it was written" in why
    (out / "results.json").write_bytes(data)
    (out / "batch.json").unlink()  # e.g. an fgcal calibrate output: no marker
    ok, why = batch.check_complete(out, fp, Options())
    assert not ok and "batch.json: missing or changed" in why


def test_skip_done_repairs_a_damaged_output(both_engines, sessions, tmp_path, capsys):
    """A finished output that lost its results.json (its batch.json still there, so it is ours) is
    calibrated again and replaced whole, not refused as a foreign directory."""
    out = tmp_path / "batch"
    shutil.copytree(both_engines["local"][1], out)
    (out / "s1" / "results.json").unlink()
    assert main(["batch", str(sessions["s1"]), "-o", str(out), "--skip-done", "--jobs", "1", "--quiet"]) == 0
    assert batch.check_complete(out / "s1", batch.session_fingerprint(sessions["s1"]), Options()) == (True, "complete")
    assert "1 calibrated" in capsys.readouterr().out


def test_bad_batch_arguments(sessions, tmp_path, capsys):
    twin = tmp_path / "elsewhere" / "s1"
    shutil.copytree(sessions["s1"], twin)
    assert main(["batch", str(sessions["s1"]), str(twin), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "both would be written to" in err and str(twin) in err
    assert main(["batch", str(sessions["s1"]), "-o", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    assert "--scheduler needs --engine dask" in capsys.readouterr().err
    assert main(["batch", str(sessions["s1"]), "-o", str(tmp_path / "o"), "--jobs", "0"]) == 2
    assert "--jobs: expected a number of workers >= 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing started


def test_inputs_never_modified(both_engines, sessions):
    # the sessions the batches read are unchanged: the regenerated ones are byte-identical
    import helpers

    for name in ("s1", "s2"):
        fresh = Path(str(sessions[name]) + "-again")
        if not fresh.exists():
            sim.write_simulation(sim.simulate(tiny_paper(), seed=int(name[1])), fresh)
        assert helpers.same_tree(sessions[name], fresh)


def test_dask_scheduler_address(both_engines, sessions, tmp_path):
    """--scheduler: the jobs go to a running cluster's scheduler (here a one-worker LocalCluster)."""
    import logging

    distributed = pytest.importorskip("distributed")
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        rc = main(["batch", str(sessions["s1"]), "-o", str(out), "--engine", "dask", "--scheduler",
                   cluster.scheduler_address, "--quiet"])
    assert rc == 0
    local = both_engines["local"][1]
    assert _results_without_time(out / "s1" / "results.json") == _results_without_time(local / "s1" / "results.json")


def test_dask_missing_is_a_clear_error(sessions, tmp_path, monkeypatch, capsys):
    import sys as _sys

    monkeypatch.setitem(_sys.modules, "distributed", None)  # as if the [dask] extra were not installed
    assert main(["batch", str(sessions["s1"]), "-o", str(tmp_path / "o"), "--engine", "dask"]) == 2
    assert "pip install 'factorgraph_cal[dask]'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
