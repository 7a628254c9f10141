"""Outputs appear whole or not at all: a directory is staged under a temporary sibling name and
renamed into place (an existing one is swapped out only when the caller allows it)."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path


class OutputPathError(ValueError):
    """An output would land on or inside an input: inputs are never modified."""


def refuse_input_overlap(out, inputs, what: str = "output", replaced_whole: bool = True) -> None:
    """Raise OutputPathError when ``out`` is one of ``inputs`` (files or directories), lies inside one of
    the input directories, or contains an input (an output directory is replaced whole) — before any work
    is done."""
    # both the resolved path and the literal one: staging happens beside the literal path, so a symlink
    # inside a session that points elsewhere still writes into the session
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
        if replaced_whole and any(o in d.parents for d in qs for o in outs):  # replacing it would take the input
            raise OutputPathError(f"{out}: the {what} contains the input {p}; inputs are never modified — "
                                  "choose an output that does not hold it (-o)")


def _read_umask() -> int:
    mask = os.umask(0o022)  # read once, at import (setting it briefly is not thread-safe)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _umask() -> int:
    return _UMASK


@contextmanager
def staged_directory(out, replace: bool = False):
    """``with staged_directory(out) as tmp:`` fill ``tmp``; on leaving, ``tmp`` becomes ``out``.

    On an exception the staged directory is removed and ``out`` is untouched.
    """
    out = Path(out)
    if out.exists() and not replace:
        raise FileExistsError(f"{out}: already exists; refusing to overwrite it (choose another output)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    tmp.chmod(0o777 & ~_umask())  # as mkdir would make it (mkdtemp makes it private)
    try:
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".old"))
            os.replace(out, old / "previous")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def staged_file(out):
    """``with staged_file(out) as tmp:`` write ``tmp`` (a Path); on leaving it is renamed to ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    tmp.chmod(0o666 & ~_umask())  # as open() would make it (mkstemp makes it private)
    try:
        yield tmp
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
