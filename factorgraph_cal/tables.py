"""CSV / Parquet tables of a session: typed columns with errors that name the row.

A table is read into raw cells (strings for CSV; Python values for Parquet),
then each column is converted by one of the ``*_column`` functions, which
raise :class:`SessionError` naming the file, the row and the column.  Row
numbers are 1-based data rows; for CSV the file line is given too (the header
is line 1).
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np


class SessionError(ValueError):
    """A session violates session-format.md.  The message names the file, the
    row or key, and what was expected."""

    def __init__(self, file, where: str, message: str):
        self.file = str(file)
        self.where = where
        self.detail = message
        loc = f"{self.file} {where}" if where else self.file
        super().__init__(f"{loc}: {message}")


class SessionWarning(UserWarning):
    """Something valid but suspicious, or ignored (unknown keys and columns)."""


# ----------------------------------------------------------------------------- reading


@dataclass
class RawTable:
    """Cells of one table, column-wise, before typing."""

    label: str  # the file, as shown in messages
    kind: str  # "csv" | "parquet"
    columns: dict[str, list]
    lines: list[int] | None  # CSV: file line of each data row

    @property
    def n_rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def where(self, i: int) -> str:
        if self.lines is not None:
            return f"row {i + 1} (line {self.lines[i]})"
        return f"row {i + 1}"

    def error(self, i: int, column: str, message: str) -> SessionError:
        return SessionError(self.label, f"{self.where(i)} column '{column}'", message)


def decode_utf8(path: Path, data: bytes) -> str:
    """UTF-8 (a BOM is accepted) or a SessionError naming the byte offset."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SessionError(path, f"line {line}", f"expected UTF-8 text, found byte 0x{data[exc.start]:02x} "
                                                 f"at offset {exc.start}") from None
    if "\x00" in text:
        line = text[: text.index("\x00")].count("\n") + 1
        raise SessionError(path, f"line {line}", "expected text, found a NUL character")
    return text


def read_csv(path: Path, label: str) -> RawTable:
    text = decode_utf8(label, path.read_bytes())
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    rows, lines, header = [], [], None
    try:
        header = next(reader, None)
        if header is None or not any(h.strip() for h in header):
            raise SessionError(label, "line 1", "expected a header row naming the columns, the file is empty")
        names = [h.strip() for h in header]
        for row in reader:
            if not row or (len(row) == 1 and not row[0].strip()):
                continue  # blank line
            if len(row) != len(names):
                raise SessionError(label, f"row {len(rows) + 1} (line {reader.line_num})",
                                   f"expected {len(names)} fields as in the header, got {len(row)}")
            rows.append(row)
            lines.append(reader.line_num)
    except csv.Error as exc:
        if "field larger than field limit" in str(exc) or "unexpected end of data" in str(exc):  # an unclosed quote
            start = 1 if header is None else lines[-1] + 1 if lines else 2
            raise SessionError(label, f"line {start}", "malformed CSV: a quoted field opened here runs on "
                                                       f"without its closing quote (to line {reader.line_num})") from None
        raise SessionError(label, f"line {reader.line_num}", f"malformed CSV: {exc}") from None
    _check_header(label, names)
    columns = {name: [r[j] for r in rows] for j, name in enumerate(names)}
    return RawTable(label, "csv", columns, lines)


def read_parquet(path: Path, label: str) -> RawTable:
    try:
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        names = [str(n) for n in table.column_names]
        columns = {n: table.column(i).to_pylist() for i, n in enumerate(names)}
    except SessionError:
        raise
    except Exception as exc:  # pyarrow raises many types for a damaged file
        raise SessionError(label, "", f"expected a readable Parquet file: {exc}") from None
    _check_header(label, names)
    return RawTable(label, "parquet", columns, None)


def _check_header(label: str, names: list[str]):
    seen = set()
    for n in names:
        if n == "":
            raise SessionError(label, "header", "expected a name for every column, found an empty one")
        if n in seen:
            raise SessionError(label, "header", f"column '{n}' appears twice")
        seen.add(n)


def require_columns(t: RawTable, required: tuple[str, ...], optional: tuple[str, ...], warn) -> None:
    missing = [c for c in required if c not in t.columns]
    if missing:
        raise SessionError(t.label, "header", f"missing required column(s) {', '.join(missing)} "
                                              f"(expected {', '.join(required)})")
    unknown = [c for c in t.columns if c not in required and c not in optional]
    if unknown:
        warn(f"{t.label}: unknown column(s) {', '.join(unknown)} ignored")


def _is_empty(v) -> bool:
    return v is None or (isinstance(v, str) and v.strip() == "")


_INT = re.compile(r"[+-]?\d+")


def _to_int(v):
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, float) and math.isfinite(v) and v == int(v):
        return int(v)
    if isinstance(v, str) and _INT.fullmatch(v.strip()):
        return int(v.strip())
    return None


def _to_float(v):
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    if isinstance(v, str):
        s = v.strip()
        if "_" in s:
            return None
        try:
            return float(s)
        except ValueError:
            return None
    return None


def _all_text_without_underscore(col) -> bool:
    return all(type(v) is str for v in col) and not any("_" in v for v in col)


def _int_fast(col, minimum):
    """The common case at C speed: every cell text that Python's ``int`` takes (which then matches
    ``[+-]?\\d+`` after stripping, underscores aside), in range.  None: let the careful loop decide
    (and name the row)."""
    if not _all_text_without_underscore(col):
        return None
    try:
        vals = np.array(list(map(int, col)), dtype=np.int64)
    except (ValueError, OverflowError):
        return None
    if np.any(np.abs(vals) >= 2**62) or (minimum is not None and np.any(vals < minimum)):
        return None
    return vals


def _float_fast(col, check):
    """The common case at C speed: every cell non-empty text that Python's ``float`` takes, no
    underscore, finite, passing ``check``.  None: let the careful loop decide (and name the row)."""
    if not _all_text_without_underscore(col):
        return None
    try:
        vals = np.array(list(map(float, col)), dtype=np.float64)
    except ValueError:
        return None
    if not np.all(np.isfinite(vals)) or (check is not None and not all(map(check, vals.tolist()))):
        return None
    return vals


def int_column(t: RawTable, name: str, *, minimum: int | None = None, empty=None) -> np.ndarray:
    """Integers; an empty cell is an error unless ``empty`` gives its value."""
    fast = _int_fast(t.columns[name], minimum)
    if fast is not None:
        return fast
    out = np.empty(t.n_rows, dtype=np.int64)
    for i, v in enumerate(t.columns[name]):
        if _is_empty(v):
            if empty is None:
                raise t.error(i, name, "expected an integer, the cell is empty")
            out[i] = empty
            continue
        iv = _to_int(v)
        if iv is None:
            raise t.error(i, name, f"expected an integer, got {v!r}")
        if minimum is not None and iv < minimum:
            raise t.error(i, name, f"expected an integer >= {minimum}, got {iv}")
        if abs(iv) >= 2**62:
            raise t.error(i, name, f"expected an integer of reasonable size, got {iv}")
        out[i] = iv
    return out


def float_column(t: RawTable, name: str, *, what: str = "a finite number", allow_empty: bool = False,
                 check=None) -> np.ndarray:
    """Finite floats; empty cells give NaN when ``allow_empty``; ``check(x) -> bool`` on each value."""
    col = t.columns[name]
    fast = _float_fast(col, check)
    if fast is not None:
        return fast
    out = np.empty(t.n_rows, dtype=np.float64)
    for i, v in enumerate(col):
        if _is_empty(v):
            if not allow_empty:
                raise t.error(i, name, f"expected {what}, the cell is empty")
            out[i] = np.nan
            continue
        fv = _to_float(v)
        if fv is None:
            raise t.error(i, name, f"expected {what}, got {v!r}")
        if not math.isfinite(fv) or (check is not None and not check(fv)):
            raise t.error(i, name, f"expected {what}, got {fv!r}")
        out[i] = fv
    return out


def str_column(t: RawTable, name: str) -> list[str]:
    col = t.columns[name]
    if all(type(v) is str for v in col):
        return [v.strip() for v in col]
    out = []
    for i, v in enumerate(t.columns[name]):
        if v is None:
            out.append("")
        elif isinstance(v, str):
            out.append(v.strip())
        else:
            raise t.error(i, name, f"expected text, got {v!r}")
    return out


# ----------------------------------------------------------------------------- time

_ISO = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?"
    r"(Z|z|[+-]\d{2}(?::?\d{2})?)?"
)


def parse_utc(text: str) -> tuple[str, tuple[int, int]]:
    """ISO-8601 → (canonical UTC string ``YYYY-MM-DDTHH:MM:SS[.f]Z``, exact sort key).

    A missing zone means UTC; an offset is applied.  Seconds 60.x are
    accepted only at the end of a UTC day that has a leap second.  Raises
    ``ValueError`` with the reason.
    """
    m = _ISO.fullmatch(text.strip())
    if not m:
        raise ValueError("expected an ISO-8601 time such as 2023-10-03T20:15:07.250Z")
    y, mo, d, hh, mm, ss = (int(g) for g in m.groups()[:6])
    frac = (m.group(7) or "").rstrip("0")
    zone = m.group(8)
    try:
        base = datetime(y, mo, d, hh, mm, min(ss, 59))
    except ValueError as exc:
        raise ValueError(f"not a valid date and time ({exc})") from None
    if ss > 60:
        raise ValueError(f"seconds must be below 60 (61 in a leap second), got {ss}")
    offset = timedelta(0)
    if zone and zone not in ("Z", "z"):
        sign = 1 if zone[0] == "+" else -1
        digits = zone[1:].replace(":", "")
        oh, om = int(digits[:2]), int(digits[2:] or 0)
        if oh > 23 or om > 59:
            raise ValueError(f"not a valid UTC offset: {zone}")
        offset = sign * timedelta(hours=oh, minutes=om)
    utc = base - offset
    if ss == 60:
        if not (utc.hour == 23 and utc.minute == 59 and _has_leap_second(utc.year, utc.month, utc.day)):
            raise ValueError("second 60 exists only at 23:59:60 UTC of a day that ends with a leap second")
    sec = ss if ss == 60 else utc.second
    canonical = f"{utc.year:04d}-{utc.month:02d}-{utc.day:02d}T{utc.hour:02d}:{utc.minute:02d}:{sec:02d}"
    if frac:
        canonical += "." + frac
    canonical += "Z"
    days = (utc.date() - datetime(1970, 1, 1).date()).days
    ns = ((utc.hour * 60 + utc.minute) * 60 + sec) * 10**9 + int((frac or "0").ljust(9, "0"))
    return canonical, (days, ns)


def _has_leap_second(y: int, m: int, d: int) -> bool:
    import erfa

    nxt = datetime(y, m, d) + timedelta(days=1)
    try:
        return erfa.dat(nxt.year, nxt.month, nxt.day, 0.0) - erfa.dat(y, m, d, 0.0) > 0.5
    except Exception:
        return False


def time_column(t: RawTable, name: str, *, unique: bool) -> tuple[str, ...]:
    out = []
    seen: dict[tuple[int, int], int] = {}
    for i, v in enumerate(t.columns[name]):
        if isinstance(v, datetime):  # Parquet timestamps: naive or aware
            if v.tzinfo is not None:
                v = v.astimezone(timezone.utc).replace(tzinfo=None)
            v = v.isoformat()
        if _is_empty(v):
            raise t.error(i, name, "expected an ISO-8601 UTC time, the cell is empty")
        if not isinstance(v, str):
            raise t.error(i, name, f"expected an ISO-8601 UTC time, got {v!r}")
        try:
            canonical, key = parse_utc(v)
        except ValueError as exc:
            raise t.error(i, name, f"{exc}, got {v.strip()!r}") from None
        if unique:
            if key in seen:
                raise t.error(i, name, f"duplicate time {canonical}: the same instant as {t.where(seen[key])}")
            seen[key] = i
        out.append(canonical)
    return tuple(out)


# ----------------------------------------------------------------------------- writing


def format_float(x: float) -> str:
    """Shortest text that reads back to the same double; NaN → empty cell."""
    return "" if x != x else repr(float(x))


def write_csv(path: Path, columns: dict[str, list[str]]):
    names = list(columns)
    n = len(columns[names[0]]) if names else 0
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    cols = [columns[c] for c in names]
    for i in range(n):
        w.writerow([c[i] for c in cols])
    path.write_text(buf.getvalue(), encoding="utf-8", newline="")


def write_parquet(path: Path, columns: dict[str, list]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table(columns), path)
