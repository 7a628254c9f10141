"""Tables read column-wise at C speed (Arrow's CSV reader), for the plain files every recorder writes.

The guarded row-by-row readers of tables.py name the first bad cell, its row and line; they cost about a
microsecond of Python per cell.  Here a *plain* CSV file — UTF-8 without BOM, no NUL, quotes or blank
lines, a header of distinct names without spaces — is read by ``pyarrow.csv`` into typed columns, and
every check the guarded reader makes is made on whole arrays.  Whenever anything is not as expected the
answer is None and the guarded reader reads the file: it then names the bad cell exactly as before, so a
message never depends on which reader ran (tests/test_bad_input_readers.py runs both).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv

_NOT_PLAIN = (b'"', b"\x00", b"\n\n", b"\r\n\r\n", b"\r\r")


_SCAN_BYTES = 1 << 24  # the plain-file scan reads 16 MB at a time: memory bounded whatever the file's size


def plain_header(path: Path) -> list[str] | None:
    """The header's names when the file at ``path`` is plain (module docstring; scanned in bounded memory),
    else None."""
    with open(path, "rb") as f:
        head = f.read(_SCAN_BYTES)
        if head[:3] == b"\xef\xbb\xbf" or head[:1] in (b"\n", b"\r", b""):
            return None
        tail = b""
        chunk = head
        while chunk:
            window = tail + chunk
            if any(b in window for b in _NOT_PLAIN):
                return None
            tail, chunk = window[-3:], f.read(_SCAN_BYTES)
    line = head.split(b"\n", 1)[0].rstrip(b"\r")
    if len(line) == len(head):  # no line end in the first 16 MB: not a header
        return None
    header = line.decode("utf-8", "replace").split(",")
    if len(set(header)) != len(header) or any(h != h.strip() or not h for h in header):
        return None
    return header


def plain_csv(path: Path, column_types: dict[str, pa.DataType], required: tuple[str, ...]) -> pa.Table | None:
    """The CSV file at ``path`` as an Arrow table when it is plain (module docstring) and holds the
    ``required`` columns, ``column_types`` giving the type of the columns it names (the others: text), or
    None (the guarded reader decides).  Arrow reads the file itself, block by block."""
    header = plain_header(path)
    if header is None or not set(required) <= set(header):
        return None
    types = {c: t for c, t in column_types.items() if c in header}
    types.update({c: pa.string() for c in header if c not in types})
    try:
        return pa_csv.read_csv(str(path), convert_options=pa_csv.ConvertOptions(
            column_types=types, strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None


def finite_floats(table: pa.Table, name: str, *, allow_null: bool = False) -> np.ndarray | None:
    """A float64 column as numpy, or None unless every value is finite (nulls — empty cells — become NaN
    where ``allow_null``)."""
    col = table.column(name)
    if col.null_count and not allow_null:
        return None
    v = col.to_numpy(zero_copy_only=False).astype(float, copy=False)
    if not np.all(np.isfinite(v[~np.isnan(v)] if allow_null else v)):
        return None
    if allow_null and np.isnan(v).sum() != col.null_count:  # a "nan" cell is the guarded reader's to judge
        return None
    return v


def stripped_text(table: pa.Table, name: str) -> np.ndarray:
    """A text column, each cell stripped of surrounding white space, as a numpy str array."""
    return np.asarray(pc.utf8_trim_whitespace(table.column(name)).to_numpy(zero_copy_only=False), dtype=str)


def first_duplicate(*keys: np.ndarray) -> tuple[int, int]:
    """(how many distinct key tuples occur more than once, the row of the first such tuple's first
    occurrence; −1 when none) over the rows of the parallel integer arrays ``keys``."""
    n = len(keys[0])
    if n < 2:
        return 0, -1
    order = np.lexsort(keys[::-1])
    same = np.ones(n - 1, dtype=bool)
    for k in keys:
        ks = k[order]
        same &= ks[1:] == ks[:-1]
    if not same.any():
        return 0, -1
    start = np.flatnonzero(np.concatenate([[True], ~same]))  # each group's first position in ``order``
    size = np.diff(np.append(start, n))
    group_first_row = np.minimum.reduceat(order, start)
    dup = size > 1
    return int(dup.sum()), int(group_first_row[dup].min())


def detections(path: Path, cameras, frames, known_ids, warn, max_id_chars: int):
    """detections.csv as session-format.md has it, every check of session._parse_detections on whole
    arrays — or None when the file is not plain or any check fails (the guarded reader then names the
    row).  Returns io.model.Detections."""
    from factorgraph_cal.io.model import Detections
    from factorgraph_cal.io.tables import RawTable, require_columns
    from factorgraph_cal.sky.catalog import canonical_star_id

    table = plain_csv(path, {"frame": pa.int64(), "x_px": pa.float64(), "y_px": pa.float64(),
                             "flux": pa.float64(), "camera": pa.string(), "star_id": pa.string()},
                      ("frame", "camera", "x_px", "y_px"))
    if table is None or table.column("frame").null_count:
        return None
    names = [str(c) for c in table.column_names]
    frame = table.column("frame").to_numpy().astype(np.int64)
    if np.any(np.abs(frame) >= 2**62) or not np.isin(frame, frames.frame).all():
        return None
    cam = stripped_text(table, "camera")
    ids = np.array([c.id for c in cameras], dtype=str)
    if not np.isin(cam, ids).all():
        return None
    x, y = finite_floats(table, "x_px"), finite_floats(table, "y_px")
    if x is None or y is None:
        return None
    cam_index = np.searchsorted(ids[np.argsort(ids)], cam)
    cam_index = np.argsort(ids)[cam_index]  # cam[k] == ids[cam_index[k]]
    width = np.array([c.width_px for c in cameras], dtype=float)[cam_index]
    height = np.array([c.height_px for c in cameras], dtype=float)[cam_index]
    if np.any((x < -0.5) | (x > width - 0.5) | (y < -0.5) | (y > height - 0.5)):
        return None
    flux = None
    if "flux" in names:
        flux = finite_floats(table, "flux", allow_null=True)
        if flux is None:
            return None
    star_id = None
    if "star_id" in names:
        raw = stripped_text(table, "star_id")
        distinct, inverse = np.unique(raw, return_inverse=True)
        if len(distinct) and max(len(s) for s in distinct.tolist()) > max_id_chars:
            return None
        canonical = [canonical_star_id(s) if s else "" for s in distinct.tolist()]
        if any(s and s not in known_ids for s in canonical):
            return None
        star_id = np.array(canonical, dtype=str)[inverse] if len(distinct) else raw
    require_columns(RawTable(str(path), "csv", dict.fromkeys(names), None), ("frame", "camera", "x_px", "y_px"),
                    ("flux", "star_id"), warn)
    if star_id is not None:
        ident = np.flatnonzero(star_id != "")
        s_code = np.unique(star_id[ident], return_inverse=True)[1]
        n_dup, row = first_duplicate(frame[ident], cam_index[ident], s_code.astype(np.int64))
        if n_dup:
            k = ident[row]
            warn(f"{path}: {n_dup} star id(s) appear twice in one (frame, camera), e.g. '{star_id[k]}' in frame "
                 f"{frame[k]} camera {cam[k]}: a sure sign of a misidentification; the calibration excludes them")
    return Detections(frame, cam, x, y, flux, star_id)
