"""Fuzzing the reader: hypothesis mutates a valid session (keys, values, table
cells, truncated files, wrong encodings, flipped bytes) and the reader must
either accept it or raise its own SessionError — nothing else.  5 × 500 cases.
"""

import shutil
import tempfile
import tomllib
import warnings
from pathlib import Path

import tomlkit
from hypothesis import given, settings
from hypothesis import strategies as st

import helpers
from factorgraph_cal.io.session import SessionError, read_session

FILES = ["session.toml", "frames.csv", "detections.csv", "stars.csv", "imu.csv", "truth.toml"]
EXAMPLES = 500

toml_scalars = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.booleans(),
)
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                                  st.dictionaries(st.text(min_size=1, max_size=8),
                                                                                  inner, max_size=3)),
                           max_leaves=6)


def _read_or_session_error(root: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            read_session(root)
        except SessionError:
            pass


def _run(mutate):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(shutil.copytree(helpers.VALID_SESSION, Path(tmp) / "s"))
        mutate(root)
        _read_or_session_error(root)


def _paths(doc, prefix=()):
    """Every key path in a TOML document (through arrays of tables too)."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out.extend(_paths(v, prefix + (k,)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append(prefix + (i,))
            out.extend(_paths(v, prefix + (i,)))
    return out


@settings(max_examples=EXAMPLES)
@given(data=st.data(), which=st.sampled_from(["session.toml", "truth.toml"]),
       action=st.sampled_from(["delete", "replace", "add"]), value=toml_values)
def test_fuzz_toml_keys_and_values(data, which, action, value):
    def mutate(root):
        p = root / which
        doc = tomllib.loads(p.read_text())
        paths = _paths(doc)
        path = data.draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        last = path[-1]
        if action == "delete":
            del parent[last]
        elif action == "replace":
            parent[last] = value
        elif isinstance(parent, dict):
            parent[data.draw(st.text(min_size=1, max_size=10))] = value
        else:
            parent.append(value)
        try:
            p.write_text(tomlkit.dumps(doc))
        except Exception:  # a value TOML cannot hold (e.g. mixed arrays in old tomlkit): write junk instead
            p.write_text(repr(doc))

    _run(mutate)


@settings(max_examples=EXAMPLES)
@given(data=st.data(), which=st.sampled_from(["frames.csv", "detections.csv", "stars.csv", "imu.csv"]),
       cell=st.one_of(st.text(max_size=20), st.sampled_from(["", "nan", "inf", "-inf", "1e400", "-1", "0",
                                                            "2023-10-03T23:59:60Z", "HIP 0", "cam1", '"', ","])))
def test_fuzz_table_cells(data, which, cell):
    def mutate(root):
        p = root / which
        lines = p.read_text().split("\n")
        row = data.draw(st.integers(0, len([x for x in lines if x]) - 1))
        fields = lines[row].split(",")
        col = data.draw(st.integers(0, len(fields) - 1))
        fields[col] = cell
        lines[row] = ",".join(fields)
        p.write_text("\n".join(lines))

    _run(mutate)


@settings(max_examples=EXAMPLES)
@given(which=st.sampled_from(FILES), fraction=st.floats(0.0, 1.0))
def test_fuzz_truncated_files(which, fraction):
    def mutate(root):
        p = root / which
        raw = p.read_bytes()
        p.write_bytes(raw[: int(len(raw) * fraction)])

    _run(mutate)


@settings(max_examples=EXAMPLES)
@given(which=st.sampled_from(FILES), encoding=st.sampled_from(["utf-16", "utf-32", "latin-1", "cp1252", "utf-8-sig"]),
       prefix=st.binary(max_size=4), insert=st.text(max_size=3))
def test_fuzz_wrong_encodings(which, encoding, prefix, insert):
    def mutate(root):
        p = root / which
        text = p.read_text()
        mid = len(text) // 2
        text = text[:mid] + insert + text[mid:]
        try:
            raw = text.encode(encoding)
        except UnicodeEncodeError:
            raw = text.encode("utf-8")
        p.write_bytes(prefix + raw)

    _run(mutate)


@settings(max_examples=EXAMPLES)
@given(data=st.data(), which=st.sampled_from(FILES), n=st.integers(1, 8))
def test_fuzz_flipped_bytes(data, which, n):
    def mutate(root):
        p = root / which
        raw = bytearray(p.read_bytes())
        for _ in range(n):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
        p.write_bytes(bytes(raw))

    _run(mutate)
