"""Calibrate many sessions: one job per session, each into ``DIR/<session directory name>/``.

A job (``calibrate_one``) reads its session, calibrates it exactly as ``fgcal
calibrate`` does (``load_for_calibration``, ``calibrate``, ``results.calibration_files``)
and writes the same files plus a completion marker, ``batch.json``, all into a
temporary sibling directory that is renamed into place (``results.write_outputs``):
an output directory therefore exists whole or not at all. ``batch.json`` is the
last file written and records the SHA-256 of every other file, of the session's
input files and the options; a directory is **complete** for ``--skip-done`` only
if its marker parses, every file it lists is there with that hash, and session
and options are still the same (otherwise the session is calibrated again and the
reason is said). Errors of one session are caught in its job and reported; the
others go on.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
import traceback
import warnings
from dataclasses import asdict, replace
from pathlib import Path

from factorgraph_cal import __version__
from factorgraph_cal.errors import CalibrationError
from factorgraph_cal.estimation import calibrate as calmod
from factorgraph_cal.images import identify
from factorgraph_cal.estimation import detections as residuals
from factorgraph_cal.estimation.detections import RESIDUALS_FILE
from factorgraph_cal.io.atomic import OutputPathError, read_regular_file
from factorgraph_cal.io.outputs import OutputDir, check_claimable, read_manifest, verify_files
from factorgraph_cal.io.results import calibration_files, write_outputs
from factorgraph_cal.io.session import read_session
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.runs import engines
from factorgraph_cal.simulation.simulate import ConfigError
from factorgraph_cal.sky.astrometry import AstrometryError

MARKER = "batch.json"
MARKER_FORMAT = "factorgraph-cal-batch/1"
SUMMARY = "batch.csv"


def load_for_calibration(path, say=None):
    """The session as ``fgcal calibrate`` calibrates it: read, and when it has images but no
    detections, detect and identify its stars first. Raises ``SessionError`` when nothing
    identified is left to calibrate with."""
    say = say or (lambda m: None)
    session = read_session(path)
    if (session.detections is None or len(session.detections) == 0) and session.images:
        say(f"no detections.csv: detecting and identifying the stars of {len(session.images)} images first")
        dets, report = identify.detect_session(session, say=say)
        for line in report.lines():
            say(f"detect: {line}")
        session = replace(session, detections=dets)
    if session.detections is None or not session.detections.identified.any():
        raise SessionError(path, "", "no identified detections to calibrate with "
                                     "(detections.csv with star_id, or images to detect them in)")
    return session


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def session_fingerprint(path) -> str:
    """SHA-256 over the relative paths and bytes of every file of a session directory."""
    root = Path(path)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix().encode()
        h.update(len(rel).to_bytes(8, "little") + rel)
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def options_dict(options) -> dict:
    d = asdict(options)
    if d.pop("families", ()):
        raise ValueError("batch: Options.families cannot be recorded in batch.json")
    return d


def marker_text(files: dict, session_path, fingerprint: str, options) -> str:
    return json.dumps({
        "format": MARKER_FORMAT,
        "software": f"factorgraph_cal {__version__}",
        "session": str(Path(session_path).resolve()),
        "session_sha256": fingerprint,
        "options": options_dict(options),
        "files": {name: _sha256(data.encode("utf-8") if isinstance(data, str) else data)
                  for name, data in files.items()},
    }, indent=1) + "\n"


def check_complete(out_dir, fingerprint: str, options) -> tuple[bool, str]:
    """Whether ``out_dir`` holds a complete, verified batch output of this session and options,
    and if not, why. Only the files of the output's own manifest are read (each a regular file
    inside it, opened without following links): a marker naming anything else is damaged."""
    out = Path(out_dir)
    if not out.exists():
        return False, "no output yet"
    try:
        manifest = read_manifest(out)
    except OutputPathError as exc:
        return False, str(exc)
    if manifest is None or manifest["kind"] != "calibration":
        return False, f"{out}: not an fgcal calibration output"
    same, missing, changed = verify_files(out, manifest["files"])
    if missing or changed:
        return False, f"{out / (missing + changed)[0]}: missing or changed since it was written"
    if MARKER not in same:
        return False, f"{out}: no {MARKER} (not written by a finished fgcal batch)"
    try:
        m = json.loads(read_regular_file(out / MARKER, 16 << 20).decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        return False, f"{out / MARKER}: unreadable ({exc})"
    if not isinstance(m, dict) or m.get("format") != MARKER_FORMAT or not isinstance(m.get("files"), dict):
        return False, f"{out / MARKER}: expected format {MARKER_FORMAT!r} with a 'files' table"
    if "results.json" not in m["files"]:
        return False, f"{out / MARKER}: does not list results.json"
    for name, digest in m["files"].items():
        if name not in same or same[name] != digest:  # names only files of the manifest, as written
            return False, f"{out / MARKER}: damaged marker ('files' names {str(name)[:60]!r}, not a file of this output)"
    if m.get("session_sha256") != fingerprint:
        return False, "the session's files changed since it was calibrated"
    if m.get("options") != options_dict(options):
        return False, f"calibrated with other options ({m.get('options')})"
    return True, "complete"


def summary_of(res: dict) -> dict:
    """What the closing table shows of a results.json."""
    return {"sigma0": res["sigma0"], "calibration_seconds": res["seconds"],
            "mapping_sigma_arcsec": {c["id"]: c["mapping_sigma_arcsec"] for c in res["cameras"]},
            "n_observations": res["n_observations"]}


def calibrate_one(session_path: str, out_dir: str, options) -> dict:
    """One job: calibrate ``session_path`` into ``out_dir`` (atomic, with the marker last).

    Never raises for a bad session: returns ``{"status": "failed", "error": ...}``.
    """
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            if not Path(session_path).is_dir():
                raise FileNotFoundError(f"{session_path}: no such session directory")
            fingerprint = session_fingerprint(session_path)
            session = load_for_calibration(session_path)
            cal = calmod.calibrate(session, options)
            files = calibration_files(cal)
            # residuals.csv as fgcal calibrate writes it, so that `fgcal report DIR/<session>` works later
            # (the report itself is left out: a batch is about throughput)
            files[RESIDUALS_FILE] = residuals.residual_table(session, cal).to_csv()
            files[MARKER] = marker_text(files, session_path, fingerprint, options)  # last: the dict keeps order
            write_outputs(out_dir, files)
            res = json.loads(files["results.json"])
            out = {"status": "ok", **summary_of(res)}
        except (SessionError, ConfigError, AstrometryError, CalibrationError, OutputPathError, OSError) as exc:
            out = {"status": "failed", "error": " ".join(str(exc).split())}
        except Exception as exc:  # a bug or an unforeseen input: reported, the batch goes on
            out = {"status": "failed", "error": f"unexpected {type(exc).__name__}: {exc}",
                   "traceback": traceback.format_exc()}
    out["seconds"] = time.perf_counter() - t0
    out["warnings"] = list(dict.fromkeys(str(w.message) for w in caught))
    return out


def plan(sessions: list, out_dir) -> list[tuple[Path, Path]]:
    """(session, output) pairs; two sessions with the same directory name are an error."""
    out_dir = Path(out_dir)
    seen = {}
    pairs = []
    for s in sessions:
        s = Path(s)
        name = s.resolve().name
        if name in seen:
            raise FileExistsError(f"{s} and {seen[name]}: both would be written to {out_dir / name} "
                                  f"(outputs are named after the session directory; rename one)")
        if name == SUMMARY or name.startswith("."):
            raise FileExistsError(f"{s}: a session directory named {name!r} cannot be a batch output name")
        seen[name] = s
        pairs.append((s, out_dir / name))
    return pairs


def run_batch(sessions: list, out_dir, options, *, engine="local", jobs=None, scheduler=None, skip_done=False,
              say=None) -> list[dict]:
    """Calibrate every session (one job each) and write ``DIR/batch.csv``; returns one row per session.

    ``DIR`` is a batch output (outputs.OutputDir, locked for the whole batch); every ``DIR/<session>``
    is a calibration output of its own, checked before any job starts."""
    say = say or (lambda m: None)
    engines.validate(engine, jobs, scheduler)
    out_dir = Path(out_dir)
    pairs = plan(sessions, out_dir)
    with OutputDir(out_dir, "batch", names=[SUMMARY], say=say) as od:
        for _, out in pairs:
            check_claimable(out, "calibration")
        od.commit(keep=True)  # DIR is marked ours now: a killed batch leaves DIR/<session> in a DIR of ours
        rows = [{"session": out.name, "path": str(s), "output": str(out)} for s, out in pairs]
        todo = []
        for k, (s, out) in enumerate(pairs):
            if skip_done:
                fp = session_fingerprint(s) if s.is_dir() else ""
                ok, why = check_complete(out, fp, options) if fp else (False, "no such session directory")
                if ok:
                    res = json.loads(read_regular_file(out / "results.json", 256 << 20).decode("utf-8"))
                    rows[k].update(status="skipped", **summary_of(res), seconds=0.0)
                    say(f"batch: {out.name}: skipped, complete in {out}")
                    continue
                if out.exists():
                    say(f"batch: {out.name}: not complete ({why}); calibrating it again")
            todo.append(k)
        n_todo = len(todo)
        count = [0]

        def done(j, res):
            k = todo[j]
            rows[k].update(res)
            count[0] += 1
            for w in res.get("warnings", ()):
                say(f"batch: {rows[k]['session']}: warning: {w}")
            if res["status"] == "ok":
                maps = ", ".join(f"{c} {v:.3f}″" if v is not None else f"{c} not estimated"
                                 for c, v in res["mapping_sigma_arcsec"].items())
                say(f"batch: [{count[0]}/{n_todo}] {rows[k]['session']}: ok, σ0 {res['sigma0']:.4f}, "
                    f"mapping σ {maps} ({res['seconds']:.1f} s)")
            else:
                say(f"batch: [{count[0]}/{n_todo}] {rows[k]['session']}: FAILED: {res['error']}")
                if res.get("traceback"):
                    say(res["traceback"].rstrip())

        if todo:
            with engines.executor(engine, jobs, scheduler, say=say) as ex:
                engines.run_jobs(ex, calibrate_one, [(str(pairs[k][0]), str(pairs[k][1]), options) for k in todo],
                         on_done=done)
        od.write(SUMMARY, summary_csv(rows))
        od.commit()
        return rows


def summary_csv(rows: list[dict]) -> str:
    """One line per (session, camera): status, σ0, mapping σ, seconds; failed sessions with their error."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["session", "status", "sigma0", "camera", "mapping_sigma_arcsec", "seconds", "error"])
    for r in rows:
        maps = r.get("mapping_sigma_arcsec") or {None: None}
        for cam, v in maps.items():
            w.writerow([r["session"], r.get("status", "not run"),
                        "" if r.get("sigma0") is None else f"{r['sigma0']:.6g}", cam or "",
                        "" if v is None else f"{v:.6g}", f"{r.get('seconds', 0.0):.2f}", r.get("error", "")])
    return buf.getvalue()


def table_text(rows: list[dict]) -> str:
    """The closing table: status, σ0, per-camera mapping sigma, time; then each failure's reason."""
    name_w = max([7] + [len(r["session"]) for r in rows])
    L = [f"{'session':<{name_w}}  {'status':<8} {'σ0':>7}  {'time s':>7}  mapping σ per camera (″)"]
    for r in rows:
        st = r.get("status", "not run")
        s0 = f"{r['sigma0']:.4f}" if r.get("sigma0") is not None else "—"
        t = f"{r['seconds']:.1f}" if st != "skipped" else "(done)"
        maps = "  ".join(f"{c} {v:.3f}" for c, v in (r.get("mapping_sigma_arcsec") or {}).items()) or "—"
        L.append(f"{r['session']:<{name_w}}  {st.upper() if st == 'failed' else st:<8} {s0:>7}  {t:>7}  {maps}")
    failed = [r for r in rows if r.get("status") == "failed"]
    for r in failed:
        L.append(f"{r['session']}: {r['error']}")
    n_ok = sum(r.get("status") == "ok" for r in rows)
    n_skip = sum(r.get("status") == "skipped" for r in rows)
    L.append(f"{len(rows)} sessions: {n_ok} calibrated, {n_skip} skipped (complete), {len(failed)} failed")
    return "\n".join(L) + "\n"
