"""The corpus of invalid sessions: each rejected with the file, the row or key, and the reason."""

import filecmp
import subprocess
import sys
import warnings

import pytest

import helpers
import invalid_cases
from factorgraph_cal.cli import main
from factorgraph_cal.io.session import SessionError, read_session


def test_corpus_is_large_enough_and_committed():
    assert len(invalid_cases.CASES) >= 25
    names = [c.name for c in invalid_cases.CASES]
    assert len(set(names)) == len(names)
    on_disk = sorted(p.name for p in helpers.INVALID_CORPUS.iterdir())
    assert on_disk == sorted(names)


def test_committed_corpus_equals_a_fresh_generation(tmp_path):
    """Keeps tests/data in step with invalid_cases.py and helpers.make_small_session()."""
    invalid_cases.generate(tmp_path)
    pairs = [(tmp_path / "valid_session", helpers.DATA / "valid_session")]
    pairs += [(tmp_path / "invalid_sessions" / c.name, helpers.INVALID_CORPUS / c.name) for c in invalid_cases.CASES]
    for fresh, committed in pairs:
        rel = committed.name
        cmp = filecmp.dircmp(fresh, committed, ignore=[".fgcal-output.json"])  # the writer's manifest
        stack = [cmp]
        while stack:
            d = stack.pop()
            assert not (d.left_only or d.right_only), (rel, d.left_only, d.right_only)
            _, mismatch, errors = filecmp.cmpfiles(d.left, d.right, d.common_files, shallow=False)
            assert not mismatch and not errors, (rel, mismatch, errors)
            stack.extend(d.subdirs.values())


def test_valid_session_reads_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = read_session(helpers.VALID_SESSION)
    assert s.camera_ids == ("cam1", "cam2", "cam_3")


@pytest.mark.parametrize("case", invalid_cases.CASES, ids=lambda c: c.name)
def test_invalid_session_is_rejected_with_location(case):
    root = helpers.INVALID_CORPUS / case.name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SessionError) as err:
            read_session(root)
    message = str(err.value)
    assert str(root / case.file) in message, message
    assert case.where in message, message
    assert case.reason in message, message


@pytest.mark.parametrize("case", invalid_cases.CASES, ids=lambda c: c.name)
def test_fgcal_info_exits_2_with_one_line(case, capsys):
    code = main(["info", str(helpers.INVALID_CORPUS / case.name)])
    captured = capsys.readouterr()
    assert code == 2
    errors = [line for line in captured.err.splitlines() if line.startswith("fgcal: error:")]
    assert len(errors) == 1 and case.reason in errors[0]
    assert "Traceback" not in captured.err
    assert captured.out == ""


def test_fgcal_info_process_exit_status_and_no_traceback():
    """The real process: exit status 2, the error on one line of stderr."""
    bad = helpers.INVALID_CORPUS / "latitude_95"
    proc = subprocess.run([sys.executable, "-m", "factorgraph_cal", "info", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("fgcal: error: ")
    assert "site.latitude_deg" in proc.stderr and "Traceback" not in proc.stderr
    ok = subprocess.run([sys.executable, "-m", "factorgraph_cal", "info", str(helpers.VALID_SESSION)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "cam_3" in ok.stdout and "identified" in ok.stdout
