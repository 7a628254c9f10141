"""Outputs that are ours, written whole or not at all, and nothing written where it does not belong.

**Ownership.** An output directory is ours only if it carries our manifest ``.fgcal-output.json``
(format ``factorgraph-cal-output/1``): the kind of output (calibration, study, session, batch,
montecarlo) and every file we wrote in it with its SHA-256. A directory without it must be empty,
or it is refused before any work starts. A replacement touches only the manifest's files; anything
else in the directory (a user's notes, ``attitude.csv``, another command's output in ``study/``) is
kept, and the run says so. A manifest file that changed since we wrote it is the user's now: the run
is refused rather than overwrite it.

**Paths.** Every name we write is a relative path checked by :func:`safe_relpath` (no absolute path,
no ``..``, no reserved ``.fgcal-`` name) and lands in the output through real directories only (a
symbolic link on the way is refused), so no name from input leaves the output.

**Commit** (write-ahead, crash-safe): the new files are staged in ``OUT/.fgcal-stage-*/``; the
journal ``OUT/.fgcal-commit.json`` (written atomically) then decides the commit: the staged files
are renamed into place one by one, the previous run's files that the new one does not have are
removed, the new manifest is written and the journal removed. Until the journal exists the previous
output is whole; once it exists, any later run into ``OUT`` (or ``fgcal report``) first completes it
(and says so). Staging left by a killed run is removed the same way.

**Concurrency.** ``OUT/.fgcal.lock`` is created exclusively (``O_CREAT|O_EXCL|O_NOFOLLOW``) and held
with ``flock`` for the whole run: a second run into the same output gets a one-line error at once; a
lock left by a killed run (no process holds its ``flock``) is taken over.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import stat
import tempfile
import time
from pathlib import Path, PurePosixPath

from factorgraph_cal import __version__
from factorgraph_cal.io.atomic import (
    TMP_PREFIX,
    OutputPathError,
    _inside,
    _make_parents,
    _replace_atomic,
    _umask,
    _write_new,
    read_regular_file,
    safe_relpath,
    sha256_file,
    signals_deferred,
)

MANIFEST = ".fgcal-output.json"
MANIFEST_FORMAT = "factorgraph-cal-output/1"
JOURNAL = ".fgcal-commit.json"
JOURNAL_FORMAT = "factorgraph-cal-commit/1"
LOCK = ".fgcal.lock"
STAGE_PREFIX = ".fgcal-stage-"
KINDS = ("calibration", "study", "session", "batch", "montecarlo", "compare")
_MAX_MANIFEST_BYTES = 64 << 20  # a manifest larger than this is not one of ours


def _our_own(name: str) -> bool:
    """The names our runs make in an output besides its files (the lock, the journal, staging)."""
    return name in (LOCK, JOURNAL) or name.startswith((STAGE_PREFIX, TMP_PREFIX))


def refuse_interrupted(directory, what: str) -> None:
    """A reader of an output (results.json, residuals.csv) refuses one whose commit was interrupted."""
    d = Path(directory)
    if os.path.lexists(d / JOURNAL):
        raise OutputPathError(f"{d}: an fgcal run was interrupted while replacing this {what}; run the command "
                              f"that writes it (or fgcal report {d}) again to complete it, then retry")


# ============================================================================ the manifest


def _manifest_error(path: Path, detail: str) -> OutputPathError:
    return OutputPathError(f"{path}: damaged fgcal manifest ({detail}); the directory is not treated as an fgcal "
                           "output — choose another output, or remove the directory yourself")


def read_manifest(out) -> dict | None:
    """The validated manifest of ``out`` (None when there is none): ``{"kind", "files": {rel: sha256}}``.
    Every listed name is checked with :func:`safe_relpath`; anything else is a damaged manifest."""
    path = Path(out) / MANIFEST
    try:
        raw = read_regular_file(path, _MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise _manifest_error(path, exc.strerror or str(exc)) from None
    try:
        m = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise _manifest_error(path, f"not valid JSON: {str(exc)[:80]}") from None
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        raise _manifest_error(path, f"expected format {MANIFEST_FORMAT!r}")
    if m.get("kind") not in KINDS:
        raise _manifest_error(path, f"'kind': expected one of {', '.join(KINDS)}")
    files = m.get("files")
    if not isinstance(files, dict):
        raise _manifest_error(path, "'files': expected a table of name → SHA-256")
    for rel, digest in files.items():
        try:
            safe_relpath(rel, "listed file")
        except OutputPathError as exc:
            raise _manifest_error(path, str(exc)) from None
        if not (isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
            raise _manifest_error(path, f"'files'.{rel!r}: expected a SHA-256 in hex")
    return {"kind": m["kind"], "files": dict(files)}


def verify_files(out, files: dict) -> tuple[dict, list[str], list[str]]:
    """Of the manifest's ``files``: (those still as written, the missing ones, the changed ones)."""
    out = Path(out)
    same, missing, changed = {}, [], []
    for rel, digest in files.items():
        p = _inside(out, PurePosixPath(rel), make_parents=False)
        try:
            ok = sha256_file(p) == digest
        except FileNotFoundError:
            missing.append(rel)
            continue
        except OSError:
            ok = False
        if ok:
            same[rel] = digest
        else:
            changed.append(rel)
    return same, missing, changed


# ============================================================================ the output directory


class OutputDir:
    """One output directory, from its claim (before any work) to its commit.

    ``with OutputDir(out, "calibration", names=[...]) as od:`` claims ``out`` (ownership, lock,
    recovery of an interrupted run); ``od.file(rel)`` gives the staging path of one output file,
    ``od.write(rel, data)`` writes it; ``od.commit()`` puts them in place (``keep=True`` keeps the
    earlier run's other files, as ``fgcal report`` and the Monte Carlo runs do). Leaving the block
    without a commit (an error, Ctrl-C, SIGTERM) removes the staging: ``out`` is as it was.
    """

    def __init__(self, path, kind: str, *, names=(), say=None, compatible=()):
        if kind not in KINDS:
            raise ValueError(f"unknown output kind {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.compatible = {kind, *compatible}
        self.names = [str(safe_relpath(n)) for n in names]
        self.say = say or (lambda m: None)
        self._lock_fd = None
        self._stage = None
        self._decided = None
        self._created: list[Path] = []
        self.previous: dict = {}  # rel → sha256 of the earlier run's files still as written
        self._stamps: dict = {}  # rel → (size, mtime_ns, inode) when last verified
        self.kept: list[str] = []  # what the last commit left in place that is not this output's

    # ---------------------------------------------------------------- claim

    def __enter__(self) -> "OutputDir":
        try:
            self._claim()
        except BaseException:
            with signals_deferred():
                self._release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if isinstance(exc, OSError) and exc.errno and not exc.filename:  # a full disk in a write that names
            exc.filename = str(self.path)  # no file: the output it was writing
        with signals_deferred():
            self._release()

    def _claim(self) -> None:
        p = self.path
        try:
            st = os.stat(p)
            if not stat.S_ISDIR(st.st_mode):
                raise OutputPathError(f"{p}: exists and is not a directory; choose another output")
        except FileNotFoundError:
            with signals_deferred():
                self._created = _make_parents(p)
        else:
            if not os.path.lexists(p / JOURNAL):
                self._foreign(read_manifest(p))  # before the lock: nothing is written into someone's folder
        with signals_deferred():  # an interrupt between creating the lock and holding it would strand it
            self._lock()
        self._recover()
        self._ownership()

    def _foreign(self, m) -> None:
        """Refuse a directory that is not ours (no manifest and not empty) or of another kind."""
        p = self.path
        if m is None:
            others = [e.name for e in os.scandir(p) if not _our_own(e.name)]
            if others:
                shown = ", ".join(sorted(others)[:4]) + (" …" if len(others) > 4 else "")
                raise OutputPathError(f"{p}: exists, is not empty ({shown}) and is not an fgcal output (no {MANIFEST}); "
                                      "fgcal replaces only its own outputs — choose another output, or empty it")
            return
        if m["kind"] not in self.compatible:
            raise OutputPathError(f"{p}: is an fgcal {m['kind']} output, not a {self.kind} output; choose another "
                                  "output")

    def _ownership(self) -> None:
        """Refuse a directory that is not ours, of another kind, or whose files changed."""
        p = self.path
        m = read_manifest(p)
        self._foreign(m)
        if m is None:
            return
        same, missing, changed = verify_files(p, m["files"])
        if changed and os.path.isdir(p / changed[0]) and not os.path.islink(p / changed[0]):
            raise OutputPathError(f"{p / changed[0]}: is a directory; fgcal wrote a file there — move it away")
        if changed:
            raise OutputPathError(f"{p / changed[0]}: changed since fgcal wrote it (SHA-256 differs from {MANIFEST})"
                                  f"{f' and {len(changed) - 1} more' if len(changed) > 1 else ''}; it is yours now — "
                                  "move it out of the output (or restore it) before writing here again")
        if missing:
            self.say(f"{p}: {len(missing)} of its files are missing ({', '.join(missing[:3])}"
                     f"{' …' if len(missing) > 3 else ''}); they are written anew")
        self.previous = same
        self._stamps = {r: self._stamp(r) for r in same}
        for rel in self.names:
            self._refuse_foreign(PurePosixPath(rel))

    def _stamp(self, rel: str):
        try:
            st = os.lstat(self.path / rel)
        except FileNotFoundError:
            return None
        return st.st_size, st.st_mtime_ns, st.st_ino

    def _refuse_foreign(self, rel: PurePosixPath) -> None:
        """A name we are about to write must not be someone else's file (or directory) in the output."""
        if str(rel) in self.previous:
            return
        target = _inside(self.path, rel, make_parents=False)
        if os.path.lexists(target):
            raise OutputPathError(f"{target}: exists and was not written by fgcal into this output; refusing to "
                                  "overwrite it (move it away)")

    def _lock(self) -> None:
        path = self.path / LOCK
        flags = os.O_RDWR | getattr(os, "O_NOFOLLOW", 0)
        for _ in range(20):
            took_over = False
            try:
                fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                try:
                    fd = os.open(path, flags | getattr(os, "O_NONBLOCK", 0))
                except FileNotFoundError:
                    continue  # released in between: try again
                except OSError as exc:
                    if exc.errno == errno.ELOOP:
                        raise OutputPathError(f"{path}: is a symbolic link; fgcal's lock is never created through a "
                                              "link — remove it") from None
                    raise
                if not stat.S_ISREG(os.fstat(fd).st_mode):
                    os.close(fd)
                    raise OutputPathError(f"{path}: is not a regular file; remove it")
                took_over = True
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.pread(fd, 512, 0).decode("utf-8", "replace")
                os.close(fd)
                try:
                    who = json.loads(holder)
                    who = f"pid {who['pid']} on {who['host']}, since {who['started_utc']}"
                except (ValueError, KeyError, TypeError):
                    who = "another process"
                raise OutputPathError(f"{self.path}: another fgcal run is writing into it ({who}); wait for it to "
                                      "finish, or choose another output") from None
            try:  # the file we locked must still be the one at the path (a releaser unlinks it)
                same = os.fstat(fd).st_ino == os.lstat(path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            if took_over:
                self.say(f"{self.path}: an earlier fgcal run into it was interrupted; taking over its lock")
            info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                               "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, info, 0)
            self._lock_fd = fd
            return
        raise OutputPathError(f"{path}: could not be locked (it keeps changing); is another fgcal run writing here?")

    def _release(self) -> None:
        if self._decided is not None:  # interrupted inside a decided commit: complete it now if we can
            self._stage, decided, self._decided = None, self._decided, None
            try:
                self._apply(*decided, self.kind)
                self.say(f"{self.path}: the interrupted commit was completed")
            except Exception:
                pass  # the journal stays: the next run into this output completes it
        if self._stage is not None:
            shutil.rmtree(self._stage, ignore_errors=True)
            self._stage = None
        if self._lock_fd is not None:
            try:
                os.unlink(self.path / LOCK)
            except FileNotFoundError:
                pass
            os.close(self._lock_fd)
            self._lock_fd = None
        for d in reversed(self._created):  # a run that created the output and wrote nothing leaves nothing
            try:
                os.rmdir(d)
            except OSError:
                break
        self._created = []

    # ---------------------------------------------------------------- recovery

    def _recover(self) -> None:
        """Complete a commit whose journal was written; remove staging and temporaries of killed runs."""
        p = self.path
        if os.path.lexists(p / JOURNAL):
            try:
                j = json.loads(read_regular_file(p / JOURNAL, _MAX_MANIFEST_BYTES).decode("utf-8"))
                assert isinstance(j, dict) and j.get("format") == JOURNAL_FORMAT
                stage = p / j["stage"]
                assert j["stage"].startswith(STAGE_PREFIX) and "/" not in j["stage"]
                new = {str(safe_relpath(r)): d for r, d in j["files"].items()}
                remove = [str(safe_relpath(r)) for r in j["remove"]]
                kind = j["kind"]
                assert kind in KINDS
            except (OSError, ValueError, KeyError, TypeError, AssertionError, OutputPathError) as exc:
                raise OutputPathError(f"{p / JOURNAL}: damaged commit journal ({type(exc).__name__}); the previous "
                                      "run's files are as it left them — check the directory and remove the journal "
                                      "yourself") from None
            self._apply(stage, new, remove, kind)
            self.say(f"{p}: completed the commit of an interrupted fgcal run ({len(new)} files)")
        left = [e.path for e in os.scandir(p)
                if e.name.startswith(STAGE_PREFIX) or (e.name.startswith(TMP_PREFIX) and e.name.endswith(".tmp"))]
        for x in left:
            if os.path.isdir(x) and not os.path.islink(x):
                shutil.rmtree(x, ignore_errors=True)
            else:
                os.unlink(x)
        if left:
            self.say(f"{p}: removed the staging an interrupted fgcal run left ({len(left)} entries)")

    def _apply(self, stage: Path, new: dict, remove: list, kind: str) -> None:
        """Roll a decided commit forward (idempotent: a second pass after a crash finds it done)."""
        p = self.path
        for rel in new:
            src = stage / rel
            dst = _inside(p, PurePosixPath(rel), make_parents=True)
            if os.path.lexists(src):
                os.replace(src, dst)
            elif not os.path.lexists(dst):
                raise OutputPathError(f"{dst}: lost during an interrupted commit (neither staged nor in place)")
        for rel in remove:
            dst = _inside(p, PurePosixPath(rel), make_parents=False)
            try:
                os.unlink(dst)
            except FileNotFoundError:
                continue
            d = dst.parent
            while d != p and not os.listdir(d):  # directories that only held our files
                os.rmdir(d)
                d = d.parent
        manifest = {"format": MANIFEST_FORMAT, "kind": kind, "files": dict(sorted(new.items()))}
        manifest["software"] = f"factorgraph_cal {__version__}"
        _replace_atomic(p / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())
        os.unlink(p / JOURNAL)
        shutil.rmtree(stage, ignore_errors=True)

    # ---------------------------------------------------------------- staging and commit

    @property
    def stage(self) -> Path:
        """The staging directory of the next commit (created on first use, inside the output)."""
        if self._stage is None:
            with signals_deferred():  # made and recorded as one step, so that an interrupt cannot strand it
                self._stage = Path(tempfile.mkdtemp(dir=self.path, prefix=STAGE_PREFIX))
            self._stage.chmod(0o777 & ~_umask())
        return self._stage

    def file(self, rel) -> Path:
        """The staging path of output file ``rel`` (its directories made); write it, then commit."""
        r = safe_relpath(rel)
        return _inside(self.stage, r, make_parents=True)

    def write(self, rel, data: str | bytes) -> Path:
        path = self.file(rel)
        _write_new(path, data.encode("utf-8") if isinstance(data, str) else data)
        return path

    def staged_names(self) -> list[str]:
        if self._stage is None:
            return []
        root = self._stage
        return sorted(Path(dp, f).relative_to(root).as_posix() for dp, _, fs in os.walk(root) for f in fs)

    def _refusals(self, names, ours=frozenset()) -> dict:
        """Raise what a commit of ``names`` would be refused for (someone else's file at one of them, an
        earlier file changed since the claim); ``ours``: names the caller will free first. Changes nothing;
        returns the earlier files still ours."""
        for rel in names:
            safe_relpath(rel)
            if rel not in ours:
                self._refuse_foreign(PurePosixPath(rel))
        # the earlier files must still be ours (unchanged since the claim) to be replaced or removed
        # (a file whose size, mtime and inode are as at the claim or the last commit is not read again: a
        # Monte Carlo study commits once per run and would otherwise re-hash every earlier run each time)
        moved = {r: d for r, d in self.previous.items() if self._stamp(r) != self._stamps.get(r)}
        same_moved, _, changed = verify_files(self.path, moved)
        if changed:
            raise OutputPathError(f"{self.path / changed[0]}: changed while this run was working; nothing was "
                                  "replaced — move it out of the output and run again")
        return {r: d for r, d in self.previous.items() if r not in moved or r in same_moved}

    def check_commit(self, ours=frozenset()) -> None:
        """Refuse now what :meth:`commit` would refuse of the staged files, before the caller removes
        anything of its own (``ours``: names it frees first, e.g. fgcal init's earlier links)."""
        self._refusals(self.staged_names(), frozenset(ours))

    def commit(self, *, keep: bool = False, remove=()) -> list[str]:
        """Put the staged files in place: the earlier run's files that are not staged again are removed
        (``keep``: kept, except ``remove``). Returns the names written."""
        stage = self.stage
        names = self.staged_names()
        for rel in names:
            fn = stage / rel
            if not stat.S_ISREG(os.lstat(fn).st_mode):
                raise OutputPathError(f"{fn}: staged output is not a regular file")
            fn.chmod(0o666 & ~_umask())
        new = {rel: sha256_file(stage / rel, sync=True) for rel in names}
        same = self._refusals(names)
        gone = [r for r in same if r not in new and (not keep or r in set(remove))]
        files = dict(new)
        if keep:
            files.update({r: d for r, d in same.items() if r not in new and r not in gone})
        journal = {"format": JOURNAL_FORMAT, "stage": stage.name, "kind": self.kind,
                   "files": files, "remove": gone}
        # files kept from before are listed too: _apply finds them in place (not staged) and keeps them
        with signals_deferred():
            _replace_atomic(self.path / JOURNAL, (json.dumps(journal) + "\n").encode())
            self._decided = (stage, files, gone)  # from here on the commit is rolled forward, never back
            self._apply(stage, files, gone, self.kind)
            self._decided = None
            self._stage = None
            self._created = []
        self.previous = files
        self._stamps = {r: self._stamp(r) for r in files}
        ours = set(files) | {MANIFEST, LOCK}
        top = {r.split("/")[0] for r in ours}
        self.kept = sorted(e.name + ("/" if e.is_dir() else "") for e in os.scandir(self.path) if e.name not in top)
        return names


def check_claimable(path, kind: str, names=()) -> None:
    """Refuse now (before any work) an output that :class:`OutputDir` would refuse later; takes no lock
    and changes nothing (batch checks every DIR/<session> this way before its jobs start)."""
    p = Path(path)
    if not os.path.lexists(p):
        return
    if not p.is_dir():
        raise OutputPathError(f"{p}: exists and is not a directory; choose another output")
    od = OutputDir(p, kind, names=names)
    if os.path.lexists(p / JOURNAL):
        return  # an interrupted commit: the run into it completes it first
    od._ownership()
