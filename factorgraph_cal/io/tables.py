"""CSV / Parquet tables of a session: typed columns with errors that name the row; and the guarded
loaders of every text input (:func:`load_toml`, :func:`load_json`, :func:`read_csv`): UTF-8, 64-bit
integers, nesting within :data:`MAX_NESTING`, cells within the CSV limit, each failure raised through
the reader's ``fail(where, expected)`` (SessionError, ResultsError, ConfigError, OutputError).

A table is read into raw cells (strings for CSV; Python values for Parquet),
then each column is converted by one of the ``*_column`` functions, which
raise :class:`SessionError` naming the file, the row and the column.  Row
numbers are 1-based data rows; for CSV the file line is given too (the header
is line 1).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import sys
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable

import erfa
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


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


# ----------------------------------------------------------------------------- guarded loading

#: ``fail(where, expected)`` → the exception to raise: each reader names its file with its own error type
Fail = Callable[[str, str], Exception]

MAX_NESTING = 32  # arrays and tables inside each other; the formats nest 5 deep at most
MAX_INT = 2**63 - 1  # TOML's integers are 64-bit; results.json's are counts and frame numbers
CSV_CELL_LIMIT = csv.field_size_limit()  # characters in one CSV cell (the csv module's limit, 131072)
_MAX_INT_DIGITS = sys.get_int_max_str_digits() or 4300  # int("…") refuses longer digit strings


def session_fail(label) -> Fail:
    return lambda where, message: SessionError(label, where, message)


def brief(value, max_chars: int = 60) -> str:
    """``repr(value)`` cut to ``max_chars`` (with the full length), for messages quoting input."""
    text = repr(value)
    if len(text) <= max_chars:
        return text
    if isinstance(value, str):
        return f"{value[:max_chars]!r}… ({len(value)} characters)"
    return f"{text[:max_chars]}… ({len(text)} characters)"


def decode_utf8(path, data: bytes, fail: Fail | None = None) -> str:
    """UTF-8 (a BOM is accepted) or an error naming the line and byte offset."""
    fail = fail or session_fail(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise fail(f"line {line}", f"expected UTF-8 text, found byte 0x{data[exc.start]:02x} "
                                   f"at offset {exc.start}") from None
    if "\x00" in text:
        line = text[: text.index("\x00")].count("\n") + 1
        raise fail(f"line {line}", "expected text, found a NUL character")
    return text


def _line_of(text: str, pos: int) -> str:
    return f"line {text.count(chr(10), 0, pos) + 1}"


def _long_integer(text: str, fail: Fail) -> Exception:
    m = re.search(r"\d[\d_]{%d,}" % _MAX_INT_DIGITS, text)
    return fail(_line_of(text, m.start()) if m else "",
                f"expected a 64-bit integer, got one of more than {_MAX_INT_DIGITS} digits")


def _too_deep(text: str, fail: Fail) -> Exception:
    """The error for nesting the parser could not follow, at the line where it passes MAX_NESTING
    (brackets counted outside quoted strings and comments)."""
    depth, quote, at = 0, None, None
    for m in re.finditer(r'\\.|["\'\[\]{}#\n]', text):
        c = m.group()
        if quote:
            if c == quote or c == "\n" and quote == "#":
                quote = None
        elif c in "\"'#":
            quote = c
        elif c in "[{":
            depth += 1
            if depth > MAX_NESTING:
                at = m.start()
                break
        elif c in "]}":
            depth -= 1
    return fail(_line_of(text, at) if at is not None else "",
                f"expected arrays and tables nested at most {MAX_NESTING} deep")


def check_structure(doc, fail: Fail) -> None:
    """Nesting at most MAX_NESTING deep and integers within 64 bits, anywhere in a parsed document
    (walked without recursion); the error names the key."""
    stack = [(doc, "", 0)]
    while stack:
        node, key, depth = stack.pop()
        if depth > MAX_NESTING:
            raise fail(f"key '{key}'", f"expected arrays and tables nested at most {MAX_NESTING} deep")
        if isinstance(node, dict):
            stack.extend((v, f"{key}.{k}" if key else str(k), depth + 1) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((v, f"{key}[{i}]", depth + 1) for i, v in enumerate(node))
        elif isinstance(node, int) and not isinstance(node, bool) and not -MAX_INT - 1 <= node <= MAX_INT:
            raise fail(f"key '{key}'", f"expected a 64-bit integer, got one of {node.bit_length() + 1} bits")


def _parse_checked(parse, text: str, fail: Fail, syntax_error) -> object:
    """``parse(text)`` with Python's own limits (recursion, int digits) and the parser's syntax errors
    turned into the reader's error, then :func:`check_structure`."""
    try:
        doc = parse(text)
    except RecursionError:
        raise _too_deep(text, fail) from None
    except ValueError as exc:  # the parsers' syntax errors are ValueErrors, and so is int("…") past its limit
        if "Exceeds the limit" in str(exc):
            raise _long_integer(text, fail) from None
        raise syntax_error(exc) from None
    check_structure(doc, fail)
    return doc


def load_toml(path: Path, label, fail: Fail | None = None, expected: str = "valid TOML") -> dict:
    """A TOML file, parsed and checked (UTF-8, valid TOML, :func:`check_structure`), or ``fail``."""
    fail = fail or session_fail(label)
    text = decode_utf8(label, Path(path).read_bytes(), fail)
    return _parse_checked(tomllib.loads, text, fail, lambda exc: fail("", f"expected {expected}: {exc}"))


def load_json(path: Path, label, fail: Fail) -> object:
    """A JSON file, parsed and checked (UTF-8, valid JSON, :func:`check_structure`), or ``fail``."""
    text = decode_utf8(label, Path(path).read_bytes(), fail)

    def syntax(exc):
        if isinstance(exc, json.JSONDecodeError):
            return fail(f"line {exc.lineno}", f"expected valid JSON: {exc.msg} (column {exc.colno})")
        return fail("", f"expected valid JSON: {exc}")
    return _parse_checked(json.loads, text, fail, syntax)


# ----------------------------------------------------------------------------- reading tables


@dataclass
class RawTable:
    """Cells of one table, column-wise, before typing."""

    label: str  # the file, as shown in messages
    kind: str  # "csv" | "parquet"
    columns: dict[str, list]
    lines: list[int] | None  # CSV: file line of each data row
    fail: Fail | None = field(default=None, repr=False)  # default: SessionError naming ``label``

    @property
    def n_rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def where(self, i: int) -> str:
        if self.lines is not None:
            return f"row {i + 1} (line {self.lines[i]})"
        return f"row {i + 1}"

    def error(self, i: int, column: str, message: str) -> Exception:
        return (self.fail or session_fail(self.label))(f"{self.where(i)} column '{column}'", message)


_FIELD_END = re.compile(r"[,\r\n]")


def _long_field(text: str, first_line: int, limit: int):
    """The cell over ``limit`` characters of the record starting at ``first_line`` (1-based, as the csv
    module counts lines): ``(line, column index, quoted, closed, length)``, or None."""
    offset = 0
    for k, ln in enumerate(io.StringIO(text, newline="")):
        if k + 1 == first_line:
            break
        offset += len(ln)
    i, n, line, col = offset, len(text), first_line, 0
    newlines = lambda a, b: text.count("\n", a, b) + text.count("\r", a, b) - text.count("\r\n", a, b)  # noqa: E731
    while i < n:
        if text[i] == '"':
            j = i + 1
            while (j := text.find('"', j)) >= 0 and text.startswith('""', j):
                j += 2
            end = n if j < 0 else j
            if j < 0 or end - i - 1 > limit:
                return line, col, True, j >= 0, end - i - 1
            line += newlines(i, end)
            i = j + 1
        else:
            m = _FIELD_END.search(text, i)
            end = m.start() if m else n
            if end - i > limit:
                return line, col, False, True, end - i
            i = end
        if i < n and text[i] == ",":
            col += 1
        elif i < n and text[i] in "\r\n":
            i += text.startswith("\r\n", i)
            line, col = line + 1, 0
        i += 1
    return None


def read_csv(path: Path, label: str, fail: Fail | None = None) -> RawTable:
    """A CSV table's cells: UTF-8, a header naming the columns, rows of as many fields; ``fail``
    makes the error (default: SessionError)."""
    fail = fail or session_fail(label)
    text = decode_utf8(label, Path(path).read_bytes(), fail)
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    rows, lines, header = [], [], None
    try:
        header = next(reader, None)
        if header is None or not any(h.strip() for h in header):
            raise fail("line 1", "expected a header row naming the columns, the file is empty")
        names = [h.strip() for h in header]
        for row in reader:
            if not row or (len(row) == 1 and not row[0].strip()):
                continue  # blank line
            if len(row) != len(names):
                raise fail(f"row {len(rows) + 1} (line {reader.line_num})",
                           f"expected {len(names)} fields as in the header, got {len(row)}")
            rows.append(row)
            lines.append(reader.line_num)
    except csv.Error as exc:
        start = 1 if header is None else lines[-1] + 1 if lines else 2
        if "field larger than field limit" in str(exc):
            found = _long_field(text, start, CSV_CELL_LIMIT)
            if found is not None and found[3]:  # a cell that ends, only too long
                line, col, quoted, _, n_chars = found
                name = names[col] if header is not None and col < len(names) else f"#{col + 1}"
                raise fail(f"line {line} column '{name}'",
                           f"expected a cell of at most {CSV_CELL_LIMIT} characters, "
                           f"got {'a quoted one' if quoted else 'one'} of {n_chars}") from None
        if "field larger than field limit" in str(exc) or "unexpected end of data" in str(exc):  # an unclosed quote
            raise fail(f"line {start}", "malformed CSV: a quoted field opened here runs on without its closing "
                                        f"quote (to line {reader.line_num})") from None
        raise fail(f"line {reader.line_num}", f"malformed CSV: {exc}") from None
    _check_header(label, names, fail)
    columns = {name: [r[j] for r in rows] for j, name in enumerate(names)}
    return RawTable(label, "csv", columns, lines, fail)


def read_parquet(path: Path, label: str) -> RawTable:
    try:
        table = pq.read_table(path)
        names = [str(n) for n in table.column_names]
        columns = {n: table.column(i).to_pylist() for i, n in enumerate(names)}
    except SessionError:
        raise
    except Exception as exc:  # pyarrow raises many types for a damaged file
        raise SessionError(label, "", f"expected a readable Parquet file: {exc}") from None
    _check_header(label, names)
    return RawTable(label, "parquet", columns, None)


def _check_header(label: str, names: list[str], fail: Fail | None = None):
    fail = fail or session_fail(label)
    seen = set()
    for n in names:
        if n == "":
            raise fail("header", "expected a name for every column, found an empty one")
        if n in seen:
            raise fail("header", f"column '{n}' appears twice")
        seen.add(n)


def require_columns(t: RawTable, required: tuple[str, ...], optional: tuple[str, ...], warn) -> None:
    missing = [c for c in required if c not in t.columns]
    if missing:
        raise (t.fail or session_fail(t.label))("header", f"missing required column(s) {', '.join(missing)} "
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
        n_digits = len(v.strip().lstrip("+-").lstrip("0")) if isinstance(v, str) else 0
        if n_digits > 19 and _INT.fullmatch(v.strip()):  # before int(), which refuses thousands of digits
            raise t.error(i, name, f"expected an integer of reasonable size (|n| < 2^62), got one of {n_digits} digits")
        iv = _to_int(v)
        if iv is None:
            raise t.error(i, name, f"expected an integer, got {brief(v)}")
        if minimum is not None and iv < minimum:
            raise t.error(i, name, f"expected an integer >= {minimum}, got {brief(iv)}")
        if abs(iv) >= 2**62:
            raise t.error(i, name, f"expected an integer of reasonable size (|n| < 2^62), got {brief(iv)}")
        out[i] = iv
    return out


def float_column(t: RawTable, name: str, *, what: str = "a finite number", allow_empty: bool = False,
                 check=None, nan_is_empty: bool = False) -> np.ndarray:
    """Finite floats; empty cells give NaN when ``allow_empty``; ``check(x) -> bool`` on each value;
    ``nan_is_empty`` (with ``allow_empty``): a NaN cell (``nan`` text, a Parquet NaN) reads as an empty one."""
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
            raise t.error(i, name, f"expected {what}, got {brief(v)}")
        if nan_is_empty and allow_empty and fv != fv:
            out[i] = np.nan
            continue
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
            raise t.error(i, name, f"expected text, got {brief(v)}")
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
            raise t.error(i, name, f"expected an ISO-8601 UTC time, got {brief(v)}")
        try:
            canonical, key = parse_utc(v)
        except ValueError as exc:
            raise t.error(i, name, f"{exc}, got {brief(v.strip())}") from None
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
    pq.write_table(pa.table(columns), path)
