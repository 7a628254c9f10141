"""Small, safe file operations that the outputs are built from: names that stay inside an output
(:func:`safe_relpath`), files created exclusively and never through a link (``O_CREAT|O_EXCL|
O_NOFOLLOW``), bounded reads of regular files only, single-file outputs replaced atomically
(:func:`staged_file`), signals deferred around renames, and the guard that keeps outputs off their
inputs (:func:`refuse_input_overlap`). Output directories, their manifest, lock and commit are
:mod:`factorgraph_cal.io.outputs`.
"""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import stat
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path, PurePosixPath

TMP_PREFIX = ".fgcal-tmp-"
RESERVED_PREFIX = ".fgcal"
_MAX_NAME_BYTES = 255  # one path component (POSIX NAME_MAX on the file systems we meet)


class OutputPathError(ValueError):
    """An output that may not be written: on or inside an input, not ours, busy, or a path that would
    leave the output."""


# ============================================================================ names


def safe_relpath(rel, where: str = "output file name") -> PurePosixPath:
    """``rel`` as a relative POSIX path that stays inside its output: no absolute path, no empty, ``.``
    or ``..`` component, no backslash or NUL, no reserved ``.fgcal`` name, components ≤ 255 bytes."""
    if not isinstance(rel, (str, PurePosixPath)) or not str(rel):
        raise OutputPathError(f"{where} {rel!r}: expected a non-empty relative path")
    text = str(rel)
    if "\0" in text or "\\" in text or text.startswith("/"):
        raise OutputPathError(f"{where} {text!r}: expected a relative path inside the output "
                              "(no absolute path, backslash or NUL)")
    parts = text.split("/")
    for p in parts:
        if p in ("", ".", ".."):
            raise OutputPathError(f"{where} {text!r}: expected a path inside the output (no empty, '.' or "
                                  "'..' component)")
        if len(p.encode("utf-8", "surrogateescape")) > _MAX_NAME_BYTES:
            raise OutputPathError(f"{where} {text[:40]!r}…: a path component longer than {_MAX_NAME_BYTES} bytes")
    if parts[0].startswith(RESERVED_PREFIX):
        raise OutputPathError(f"{where} {text!r}: names starting with {RESERVED_PREFIX!r} are fgcal's own")
    return PurePosixPath(text)


def _inside(root: Path, rel: PurePosixPath, *, make_parents: bool) -> Path:
    """``root / rel`` after checking that every directory on the way is a real directory (not a link),
    creating the missing ones when asked."""
    d = root
    for part in rel.parts[:-1]:
        d = d / part
        try:
            st = os.lstat(d)
        except FileNotFoundError:
            if not make_parents:
                return root / rel
            os.mkdir(d, 0o777)
            continue
        if not stat.S_ISDIR(st.st_mode):
            kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a directory"
            raise OutputPathError(f"{d}: is {kind}; fgcal writes its outputs only through real directories "
                                  "inside the output (remove or rename it)")
    return root / rel


# ============================================================================ small atomic writes


def _read_umask() -> int:
    mask = os.umask(0o022)  # read once, at import (setting it briefly is not thread-safe)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _umask() -> int:
    return _UMASK


def sha256_file(path, sync: bool = False) -> str:
    """SHA-256 of a regular file, opened without following a link; anything else is an OSError. ``sync``:
    also flush it to disk (a staged file, before the commit that makes it the output)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        h = hashlib.sha256()
        with os.fdopen(fd, "rb", closefd=False) as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        if sync:
            os.fsync(fd)
        return h.hexdigest()
    finally:
        os.close(fd)


def read_regular_file(path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``, opened without following a link (a FIFO, a
    device such as /dev/zero or a link is an OSError; so is a larger file)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"larger than {max_bytes} bytes", str(path))
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read(max_bytes + 1)[:max_bytes]
    finally:
        os.close(fd)


def _write_new(path: Path, data: bytes) -> None:
    """Write a file that must not exist yet (``O_EXCL|O_NOFOLLOW``), with the umask's mode, synced."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException as exc:
        os.close(fd)
        Path(path).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno and not exc.filename:  # os.write names no file: this one
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    os.close(fd)


def copy_file(src, dst, chunk_bytes: int = 1 << 20) -> None:
    """Copy ``src`` (a link followed) to the new file ``dst`` (``O_EXCL|O_NOFOLLOW``); an error names the
    file it concerns: a read error ``src``, a write error (a full disk) ``dst``."""
    with open(src, "rb") as fsrc:
        fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
        try:
            while True:
                try:
                    chunk = fsrc.read(chunk_bytes)
                except OSError as exc:
                    raise OSError(exc.errno, exc.strerror, str(src)) from None
                if not chunk:
                    break
                view = memoryview(chunk)
                try:
                    while view:
                        view = view[os.write(fd, view):]
                except OSError as exc:
                    raise OSError(exc.errno, exc.strerror, str(dst)) from None
        except BaseException:
            os.close(fd)
            Path(dst).unlink(missing_ok=True)
            raise
        os.close(fd)


def _replace_atomic(path: Path, data: bytes) -> None:
    """``path`` replaced by ``data`` in one rename (a temporary ``.fgcal-tmp-*`` beside it first)."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=TMP_PREFIX, suffix=".tmp")  # O_EXCL|O_NOFOLLOW
    os.close(fd)
    tmp = Path(name)
    try:
        tmp.unlink()
        _write_new(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def signals_deferred():
    """SIGTERM and SIGINT wait while a commit, a release or the taking of a lock runs, and are handled
    on leaving: their few renames are not left half done by a Ctrl-C or a scheduler's kill (SIGKILL is
    the journal's job). Python's handlers are swapped for a recorder rather than the signals masked: a
    mask covers one thread, and the OS hands a process's signal to any thread (OpenBLAS, rerun …)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list = []
    sigs = (signal.SIGTERM, signal.SIGINT)
    old = {s: signal.getsignal(s) for s in sigs}
    for s in sigs:
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s in sigs:
            signal.signal(s, old[s] if old[s] is not None else signal.SIG_DFL)
        if pending:
            handler = old[pending[0]]
            if callable(handler):
                handler(pending[0], None)
            elif handler in (signal.SIG_DFL, None):
                os.kill(os.getpid(), pending[0])  # the default action, now that it is back


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def staged_file(out):
    """``with staged_file(out) as tmp:`` write ``tmp`` (a Path); on leaving it is renamed to ``out``.

    The temporary is ``.<name>.fgcal-<pid>.tmp`` beside ``out``, created exclusively (never through a
    link); one left by a killed run (its process is gone) is removed by the next run writing ``out``."""
    out = Path(out)
    with signals_deferred():  # the directories and the temporary are made and recorded as one step
        created = _make_parents(out.parent)
    tmp = out.parent / f".{out.name}.fgcal-{os.getpid()}.tmp"
    try:
        for old in out.parent.glob(f".{glob_escape(out.name)}.fgcal-*.tmp"):
            pid = old.name[len(out.name) + 8:-4]
            if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)) and not old.is_symlink():
                old.unlink(missing_ok=True)
        if os.path.lexists(tmp):  # this process's own, left by an interrupted call (a link is removed, not followed)
            os.unlink(tmp)
        with signals_deferred():
            _write_new(tmp, b"")
        yield tmp
        with signals_deferred():
            os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        for d in reversed(created):  # a failed run leaves no directory it made for the file
            try:
                os.rmdir(d)
            except OSError:
                break
        raise


def _make_parents(d: Path) -> list[Path]:
    """``mkdir -p d``, returning the directories it made (outermost first)."""
    missing = []
    q = Path(os.path.abspath(d))
    while not os.path.lexists(q):
        missing.append(q)
        q = q.parent
    made = []
    for m in reversed(missing):
        try:
            os.mkdir(m, 0o777)
        except FileExistsError:  # another run made it in between: not ours to remove
            if not os.path.isdir(m) or os.path.islink(m):
                raise
            continue
        made.append(m)
    return made


def glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def check_single_file_target(path, looks_ours, what: str) -> None:
    """A single-file output (attitude CSV, rerun recording) may replace only a file that ``looks_ours``
    (a callable on its first bytes) says is one of ours; a directory, a link or someone else's file is
    refused before any work."""
    p = Path(path)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        raise OutputPathError(f"{p}: is a directory; give the file name of the {what}")
    if not stat.S_ISREG(st.st_mode):
        raise OutputPathError(f"{p}: exists and is not a regular file (a link?); the {what} is written only "
                              "as a new file or over an earlier one of fgcal's")
    with open(p, "rb") as f:
        head = f.read(4096)
    if not looks_ours(head):
        raise OutputPathError(f"{p}: exists and is not an fgcal {what}; refusing to overwrite it "
                              "(choose another name, or remove it)")


# ============================================================================ inputs


def refuse_input_overlap(out, inputs, what: str = "output", replaced_whole: bool = True) -> None:
    """Raise OutputPathError when ``out`` is one of ``inputs`` (files or directories), lies inside one of
    the input directories, or (``replaced_whole``) contains an input — before any work is done."""
    outs = {Path(out).resolve(), Path(os.path.abspath(out))}
    for p in inputs:
        if p is None:
            continue
        q = Path(p).resolve()
        qs = {q, Path(os.path.abspath(p))}
        if outs & qs:
            raise OutputPathError(f"{out}: the {what} is the input {p}; inputs are never modified — "
                                  "choose another output (-o)")
        if any(d.is_dir() and d in o.parents for d in qs for o in outs):
            raise OutputPathError(f"{out}: the {what} lies inside the input {p}; inputs are never modified — "
                                  "choose an output outside it (-o)")
        if replaced_whole and any(o in d.parents for d in qs for o in outs):
            raise OutputPathError(f"{out}: the {what} contains the input {p}; inputs are never modified — "
                                  "choose an output that does not hold it (-o)")


def link_chain(path, max_links: int = 40) -> tuple[list[str], str]:
    """(every symbolic link met on the way from ``path`` to what it names, each as the absolute path it
    was met at; that final real path). A link loop or a chain longer than ``max_links`` is ELOOP."""
    met: list[str] = []
    todo = [c for c in os.path.abspath(path).split("/") if c]
    cur = "/"
    while todo:
        c = todo.pop(0)
        if c in ("", "."):
            continue
        if c == "..":
            cur = os.path.dirname(cur)
            continue
        nxt = os.path.join(cur, c)
        if not os.path.islink(nxt):
            cur = nxt
            continue
        met.append(nxt)
        if len(met) > max_links:
            raise OSError(errno.ELOOP, "too many levels of symbolic links", str(path))
        target = os.readlink(nxt)
        if target.startswith("/"):
            cur = "/"
        todo = [t for t in target.split("/") if t] + todo
    return met, cur


def refuse_files_inside(out, files, what: str) -> None:
    """Raise OutputPathError when one of ``files`` (inputs) is inside ``out`` or reaches it through a
    symbolic link anywhere on its way: replacing ``out`` would replace the input (a link into an earlier
    session's images would be left pointing at itself)."""
    roots = {os.path.realpath(out), os.path.abspath(out)}
    inside = lambda p: any(p == r or p.startswith(r.rstrip("/") + "/") for r in roots)  # noqa: E731
    for f in files:
        try:
            met, real = link_chain(f)
        except OSError as exc:
            raise OutputPathError(f"{f}: {exc.strerror}; expected an image file") from None
        hit = next((p for p in [*met, real] if inside(p)), None)
        if hit is not None:
            via = ("lies" if not met else f"is a link to {real}," if hit == real
                   else f"is reached through the link {hit},")
            raise OutputPathError(f"{f}: {via} inside the {what} {out}; writing {out} would replace it "
                                  "(inputs are never modified) — copy the images out of it first, or choose "
                                  "another output")
