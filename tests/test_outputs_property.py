"""Property (issue 16): random sequences of fgcal commands over one working folder holding the user's own
files and sessions — calibrate, study, attitude, report, detect, batch, simulate, montecarlo, init --link
and --copy (issue 30: from a folder of frames, and from one of links into out1's images), the user
replacing one of init's links by a copy, re-runs, outputs pointed at each other's folders and at the
user's, SIGTERM at random moments — leave the user's files and the inputs byte-identical, write nothing
outside the commands' outputs, end every non-zero exit with one line and no traceback, leave no link
loop, change nothing when an init is refused, and leave every output whole (or completed by the next run
into it).

Each command runs in a forked child of this process (a real process: SIGTERM ends it as it would end
fgcal, its open files and locks die with it) with the numerics stubbed by results computed once with the
real code: the property is about files, and 500 examples must fit in CI's budget (FGCAL_PROPERTY_EXAMPLES
sets the count; README, "Bad input and what is never lost", gives the nightly size).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import signal
import sys
import traceback
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import helpers  # noqa: E402
from factorgraph_cal.io import atomic, outputs  # noqa: E402
from factorgraph_cal.simulation import simulate as sim  # noqa: E402
from factorgraph_cal.cli import main  # noqa: E402

EXAMPLES = int(os.environ.get("FGCAL_PROPERTY_EXAMPLES", "500"))
USER_FILES = {"user/notes.txt": b"mount re-shimmed 12 Dec\n", "user/results.json": b'{"accuracy": 0.93}\n',
              "user/src/train.py": b"print('x')\n", "study.csv": b"my,own\n", "thesis.rrd": b"not a recording\n",
              "att.csv": b"a,b\n1,2\n"}
USER_TREES = ("user/", "imgs/", "sessions/a/", "sessions/b/", "frames/")  # the user's: nothing may appear in them
MIXED_COPY = "mixed/images/cam1/000001.fits"  # in the template's init session 'mixed': the user's copy
FRAME_HEADER = {"XPIXSZ": 6.9, "FOCALLEN": 35.0, "SITELAT": 52.08, "SITELONG": 4.37}


def write_frames(root: Path) -> None:
    """frames/cam1: three tiny FITS frames for fgcal init; frames/into: relative links to the images of
    the template's init session 'copied' (a source that reaches into an output)."""
    import numpy as np
    from astropy.io import fits

    for k in range(3):
        h = fits.Header({"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}", **FRAME_HEADER})
        (root / "frames" / "cam1").mkdir(parents=True, exist_ok=True)
        fits.PrimaryHDU(np.full((16, 24), 100 + k, dtype=np.uint16), header=h).writeto(
            root / "frames" / "cam1" / f"{k}.fits")
        (root / "frames" / "into").mkdir(exist_ok=True)
        os.symlink(f"../../copied/images/cam1/{k:06d}.fits", root / "frames" / "into" / f"{k:06d}.fits")


def tiny_cfg(name: str) -> dict:
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 24.0
    cfg["scene"]["mag_limit"] = 5.5
    cfg["scene"]["name"] = name
    return cfg


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """The working folder every example starts from, and the stubs (real results, computed once)."""
    from dataclasses import replace

    from factorgraph_cal.images import identify
    from factorgraph_cal.estimation import detections as residuals
    from factorgraph_cal.analysis import study
    from factorgraph_cal.estimation.calibrate import Options, calibrate
    from factorgraph_cal.analysis.montecarlo import run_seed
    from factorgraph_cal.io.session import read_session
    from factorgraph_cal.analysis.virtual_camera import VirtualCamera, frame_stars

    base = tmp_path_factory.mktemp("property")
    root = base / "ex" / "work"  # built where every example runs: init's absolute links stay valid in a copy
    for rel, data in USER_FILES.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    sims = {}
    for name, seed in (("a", 3), ("b", 4)):
        sims[name] = sim.simulate(tiny_cfg(f"night-{name}"), seed=seed)
        sim.write_simulation(sims[name], root / "sessions" / name)
        (root / "sessions" / name / outputs.MANIFEST).unlink()  # recorded by the user's rig: not ours
    shutil.copytree(helpers.SAMPLE_IMAGES, root / "imgs")
    write_frames(root)
    imgs = read_session(root / "imgs")
    dets, report = identify.detect_session(imgs)
    cache = {"calibrate": {}, "residuals": {}, "study": {}}
    sessions = [read_session(root / "sessions" / n) for n in ("a", "b")] + [replace(imgs, detections=dets)]
    for s, opts in zip(sessions, (Options(), Options(), Options(fix_intrinsics=True))):
        cal = calibrate(s, opts)
        cache["calibrate"][s.name] = cal
        cache["residuals"][s.name] = residuals.residual_table(s, cal)
        d = base / f"cal-{s.name}"
        from factorgraph_cal.io.results import calibration_files, write_outputs

        write_outputs(d, calibration_files(cal))
        vc = VirtualCamera.from_results(d / "results.json", s)
        stars = frame_stars(s, vc)
        cache["study"][s.name] = study.run_study(vc, stars)
    run = run_seed(tiny_cfg("mc"), 1, Options())
    assert run["status"] == "ok"
    for out, mode in (("copied", "--copy"), ("linked", "--link"), ("mixed", "--link")):
        assert main(["init", str(root / out), "--camera", f"cam1={root / 'frames' / 'cam1'}", mode, "--quiet"]) == 0
    mine = root / MIXED_COPY  # the user replaced one of mixed's links by a copy: theirs now
    data = mine.read_bytes()
    mine.unlink()
    mine.write_bytes(data)
    os.rename(root, base / "template")
    os.rmdir(base / "ex")
    return Template(base / "template", sims["a"], (dets, report), cache, run)


class Template(tuple):
    """(working folder, simulation, detections, cache, Monte Carlo run), with a short repr for hypothesis."""

    def __new__(cls, *items):
        return super().__new__(cls, items)

    def __repr__(self) -> str:
        return f"Template({self[0]})"


class InlineExecutor:
    """The jobs of batch and montecarlo run in the command's own process (the engines are tested in
    test_batch.py; spawning workers per example would not fit the budget)."""

    def submit(self, fn, *args):
        f = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - as a pool would hand it back
            if isinstance(exc, KeyboardInterrupt):
                raise
            f.set_exception(exc)
        return f


@contextmanager
def _inline(*a, **k):
    yield InlineExecutor()


@pytest.fixture(scope="module")
def stubs(template):
    from factorgraph_cal.estimation import calibrate as calmod
    from factorgraph_cal.runs import engines
    from factorgraph_cal.images import identify
    from factorgraph_cal.analysis import montecarlo
    from factorgraph_cal.inspection import report
    from factorgraph_cal.estimation import detections as residuals
    from factorgraph_cal.analysis import study
    from factorgraph_cal.inspection import viz

    _, sim_a, detected, cache, run = template
    mp = pytest.MonkeyPatch()
    mp.setattr(calmod, "calibrate", lambda session, options=None, say=None: cache["calibrate"][session.name])
    mp.setattr(residuals, "residual_table", lambda session, cal: cache["residuals"][session.name])
    mp.setattr(report, "build_html", lambda *a, **k: "<html>stub report</html>\n")
    mp.setattr(viz, "record", lambda path, *a, **k: Path(path).write_bytes(b"RRF2 stub recording"))
    mp.setattr(study, "run_study", lambda vc, stars, **k: cache["study"]["night-a"])
    mp.setattr(study, "figures", lambda rows, theta, res, out, **k: [
        (Path(out) / n).write_bytes(b"\x89PNG stub") for n in ("figure2.png", "figure3.png")])
    mp.setattr(identify, "detect_session", lambda session, **k: detected)
    mp.setattr(sim, "simulate", lambda cfg, seed=0, images=False, progress=None: sim_a)
    mp.setattr(montecarlo, "run_seed", lambda cfg, seed, options: dict(run, seed=seed))
    mp.setattr(montecarlo, "plots", lambda runs, stats, out: [
        (Path(out) / n).write_bytes(b"\x89PNG stub") and n for n in ("normalized_errors.png", "nees.png", "mapping.png")])
    mp.setattr(engines, "executor", _inline)
    yield
    mp.undo()


# ============================================================================ commands

SESSION = st.sampled_from(["sessions/a", "sessions/b"])
TARGET = st.sampled_from(["out1", "out2", "out1/study", "out2/sub", "user", "sessions", "sessions/a", ".", "imgs",
                          "sessions/a-calibration", "linked"])
INIT_TARGET = st.sampled_from(["copied", "linked", "mixed", "out1", "out2", "user", ".", "sessions/a"])
RRD = st.sampled_from(["out1/s.rrd", "rec.rrd", "thesis.rrd", "user/notes.txt", "out2", "out1/results.json"])
CSV = st.sampled_from(["att.csv", "mine.csv", "out1/attitude.csv", "user/notes.txt", "out2"])


@st.composite
def command(draw):
    kind = draw(st.sampled_from(["calibrate", "calibrate", "study", "attitude", "report", "detect", "batch",
                                 "simulate", "montecarlo", "init", "init", "@copy-link"]))
    if kind == "@copy-link":  # not fgcal: the user replaces one of init's links in a folder by a copy
        return ["@copy-link", draw(st.sampled_from(["linked", "copied", "out1", "out2"]))], None
    if kind == "init":
        argv = ["init", draw(INIT_TARGET), "--camera", "cam1=" + draw(st.sampled_from(["frames/cam1", "frames/cam1",
                                                                               "frames/into"]))]
        argv += [draw(st.sampled_from(["--link", "--copy"]))]
    elif kind == "calibrate":
        argv = ["calibrate", draw(SESSION)]
        if draw(st.booleans()):
            argv += ["-o", draw(TARGET)]
        if draw(st.booleans()):
            argv.append("--no-report")
        if draw(st.booleans()):
            argv += ["--rrd", draw(RRD)]
    elif kind in ("study", "attitude"):
        argv = [kind, draw(SESSION), "--calibration", draw(st.sampled_from(["out1", "out2", "sessions/a-calibration",
                                                                             "user"])) + "/results.json"]
        if draw(st.booleans()):
            argv += ["-o", draw(TARGET if kind == "study" else CSV)]
    elif kind == "report":
        argv = ["report", draw(TARGET)]
    elif kind == "detect":
        argv = ["detect", "imgs", "-o", draw(TARGET)]
    elif kind == "batch":
        argv = ["batch", *draw(st.lists(SESSION, min_size=1, max_size=2, unique=True)), "-o", draw(TARGET)]
        if draw(st.booleans()):
            argv.append("--skip-done")
    elif kind == "simulate":
        argv = ["simulate", draw(TARGET)]
    else:
        argv = ["montecarlo", "--runs", "2", "-o", draw(TARGET)]
        if draw(st.booleans()):
            argv.append("--skip-done")
    if kind not in ("report",):
        argv.append("--quiet") if kind not in ("attitude",) else None
    term = draw(st.one_of(st.none(), st.floats(0.0, 0.4)))
    return argv, term


def outputs_of(argv) -> list[str]:
    """Where a command may write (relative to the working folder): its output directories and files."""
    kind = argv[0]
    opt = {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("-")}
    if kind == "calibrate":
        outs = [opt.get("-o", f"{argv[1]}-calibration")]
        return outs + ([opt["--rrd"]] if "--rrd" in opt else [])
    if kind == "study":
        return [opt.get("-o", str(Path(opt["--calibration"]).parent / "study"))]
    if kind == "attitude":
        return [opt.get("-o", str(Path(opt["--calibration"]).parent / "attitude.csv"))]
    if kind == "report":
        return [argv[1]]
    if kind in ("detect", "batch", "montecarlo"):
        return [opt["-o"]]
    return [argv[1]]


def run_forked(argv, cwd: Path, term_after, log: Path) -> tuple[int, str]:
    """``fgcal argv`` in a forked child (cwd, stderr to ``log``); SIGTERM after ``term_after`` s if given."""
    import time

    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        rc = 1
        try:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.chdir(cwd)
            sys.stdout = open(os.devnull, "w")
            sys.stderr = open(log, "w")
            rc = main(argv)
        except BaseException:  # noqa: BLE001 - a traceback is what the property looks for
            traceback.print_exc()
        finally:
            try:
                sys.stderr.flush()
            finally:
                os._exit(rc if isinstance(rc, int) else 1)
    if term_after is not None:
        time.sleep(term_after)
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), log.read_text(errors="replace") if log.exists() else ""


def copy_a_link(work: Path, target: str) -> dict:
    """The user replaces the first image link in ``target``/images/cam1 by a copy of what it shows; the
    copy is theirs from now on (relative path → its tree entry)."""
    d = work / target / "images" / "cam1"
    links = sorted(p for p in d.iterdir() if p.is_symlink() and p.is_file()) if d.is_dir() else []
    if not links:
        return {}
    data = links[0].read_bytes()
    links[0].unlink()
    links[0].write_bytes(data)
    return {links[0].relative_to(work).as_posix(): hashlib.sha256(data).hexdigest()}


def _loops(p: Path) -> bool:
    try:
        os.stat(p)
    except OSError as exc:
        return exc.errno == errno.ELOOP
    return False


def under(rel: str, outs, work: Path) -> bool:
    """Inside one of the outputs, or a directory made to hold one."""
    for o in outs:
        o = os.path.normpath(o)
        if o == "." or rel == o or rel.startswith(o + "/") or (o.startswith(rel + "/") and (work / rel).is_dir()):
            return True
    return False


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                 HealthCheck.data_too_large])
@given(st.lists(command(), min_size=1, max_size=4))
def test_random_command_sequences_lose_nothing(template, stubs, tmp_path_factory, seq):
    root0 = template[0]
    ex = root0.parent / "ex"
    shutil.rmtree(ex, ignore_errors=True)
    ex.mkdir()
    work = ex / "work"
    shutil.copytree(root0, work, symlinks=True)
    logs = ex / "logs"
    logs.mkdir()
    before = helpers.tree(work)
    protected = {k: v for k, v in before.items() if k.split("/")[0] in ("user", "sessions", "imgs", "frames")
                 or k in USER_FILES or k == MIXED_COPY}
    allowed = []
    now = before
    for k, (argv, term) in enumerate(seq):
        if argv[0] == "@copy-link":
            mine = copy_a_link(work, argv[1])
            protected.update(mine)
            now = {**now, **mine}
            allowed.append(argv[1])
            continue
        prev = now if argv[0] == "init" and term is None else None
        rc, err = run_forked(argv, work, term, logs / f"{k}.txt")
        where = f"{' '.join(argv)} (SIGTERM after {term} s)" if term is not None else " ".join(argv)
        assert "Traceback" not in err, (where, err)
        if rc == 2:
            assert len([ln for ln in err.splitlines() if ln.startswith("fgcal: error:")]) == 1, (where, err)
        elif rc in (130, -signal.SIGTERM):
            assert term is not None, (where, rc, err)
        else:
            assert rc == 0, (where, rc, err)
        allowed += outputs_of(argv)
        now = helpers.tree(work)
        lost = {p: h for p, h in protected.items() if now.get(p) != h}
        assert not lost, (where, lost)
        added = [p for p in now if p not in before and p.startswith(USER_TREES)]  # refused outputs add nothing
        assert not added, (where, added)
        stray = [p for p, h in now.items() if before.get(p) != h and not under(p, allowed, work)]
        assert not stray, (where, stray)
        assert sorted(os.listdir(ex)) == ["logs", "work"], (where, os.listdir(ex))
        loops = [p for p in now if now[p].startswith("-> ") and _loops(work / p)]
        assert not loops, (where, loops)  # a link loop is a lost image (issue 30 item 1)
        if prev is not None and rc == 2:
            assert now == prev, (where, err, {p for p in set(now) | set(prev) if now.get(p) != prev.get(p)})
    # nothing of ours is left lying about (a SIGTERM ends a run as Ctrl-C does: staging, journal and lock
    # go with it), and every output's files are as its manifest says
    for dp, dns, fns in os.walk(work):
        for n in fns + dns:
            assert not (n.startswith(outputs.STAGE_PREFIX) or n.startswith(atomic.TMP_PREFIX) or n == outputs.JOURNAL
                        or n == outputs.LOCK or n.endswith(".tmp")), (seq, dp, n)
        if outputs.MANIFEST in fns:
            m = outputs.read_manifest(dp)
            same, missing, changed = outputs.verify_files(dp, m["files"])
            assert not missing and not changed, (seq, dp, missing, changed)
    shutil.rmtree(ex)
