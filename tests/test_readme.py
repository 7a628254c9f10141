"""Issue 29 items 1, 4 and 7: every command and option the README shows is current — each ``fgcal …`` it
shows names a subcommand, and each ``--option`` (and each listed choice) is one that subcommand's
``--help`` lists; the set-up commands are the ones .ci/run runs; the page stays a map (≤ 400 lines)."""

import re

import pytest

import helpers
from factorgraph_cal.cli.main import build_parser

README = (helpers.REPO / "README.md").read_text(encoding="utf-8")
TEST_COMMAND = "python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && .venv/bin/python -m pytest"
MAIN_COMMAND = ("python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/fgcal calibrate "
                "data/sample-session")
PLACEHOLDERS = {"COMMAND"}  # `fgcal COMMAND --help`


def _parsers() -> dict:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return {"": parser, **sub.choices}


PARSERS = _parsers()
HELPS = {name: p.format_help() for name, p in PARSERS.items()}
CHOICES = {name: {o: a.choices for a in p._actions for o in a.option_strings if a.choices}
           for name, p in PARSERS.items()}


def _pieces() -> list[str]:
    """The README's inline code spans and the lines of its code blocks."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", README, flags=re.S)
    prose = re.sub(r"```[a-z]*\n.*?```", "", README, flags=re.S)
    return re.findall(r"`([^`\n]+)`", prose) + [line for b in blocks for line in b.splitlines()]


def _invocations() -> list[tuple[str, str]]:
    """(subcommand, the rest of its span) for every ``fgcal SUB …`` the README shows."""
    out = []
    for piece in _pieces():
        for m in re.finditer(r"(?:^|[\s/$(])fgcal (\S+)(.*?)(?=(?:[\s/$(])fgcal |$)", piece):
            out.append((m.group(1), m.group(2)))
    return out


def _options(text: str) -> list[str]:
    return re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", text)


def test_the_readme_shows_every_command():
    shown = {sub for sub, _ in _invocations()}
    assert set(HELPS) - {""} <= shown, sorted(set(HELPS) - {""} - shown)


@pytest.mark.parametrize("sub,rest", sorted(set(_invocations())))
def test_each_shown_command_and_option_is_current(sub, rest):
    if sub in PLACEHOLDERS:
        return
    if sub.startswith("-"):
        sub, rest = "", sub + rest  # fgcal --help, fgcal --version
    assert sub in HELPS, f"`fgcal {sub}`: no such command (fgcal --help)"
    text = HELPS[sub]
    for opt in _options(rest):
        assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), f"`fgcal {sub} {opt}`: not in its --help"
    for opt, choices in re.findall(r"(--[a-z][a-z0-9-]*) ([a-z][a-z0-9-]*(?:\|[a-z][a-z0-9-]*)+)", rest):
        for c in choices.split("|"):  # `--preset paper|images|…`: every choice listed is one --help lists
            assert re.search(rf"[{{,|\s]{re.escape(c)}[}},|:\s]", text), f"`fgcal {sub} {opt} {c}`: not a choice"
        if opt in CHOICES[sub]:  # and a list of choices is the whole list (issue 29: --preset lacked two)
            assert set(choices.split("|")) == set(CHOICES[sub][opt]), f"`fgcal {sub} {opt}`: {sorted(CHOICES[sub][opt])}"


def test_options_shown_alone_are_options_of_fgcal():
    """A span that is an option by itself (`--rig temperature`, `--no-imu`) is one of some command's."""
    every = "\n".join(HELPS.values())
    alone = [p for p in _pieces() if p.startswith("--")]
    assert len(alone) >= 10
    for p in alone:
        for opt in _options(p):
            assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", every), f"`{p}`: {opt} is no fgcal option"


def test_the_setup_commands_are_what_ci_runs():
    blocks = [b.strip() for b in re.findall(r"```bash\n(.*?)```", README, flags=re.S)]
    assert blocks[:2] == [MAIN_COMMAND, TEST_COMMAND]  # the two set-up commands, at the top
    assert TEST_COMMAND in (helpers.REPO / ".ci" / "run").read_text()


def test_quick_start_activates_once_then_bare_fgcal():
    quick = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert "source .venv/bin/activate" in quick
    after = README.split("source .venv/bin/activate", 1)[1]
    assert ".venv/bin/" not in after  # after the activation, bare commands only


def test_the_readme_is_a_map():
    assert len(README.splitlines()) <= 400
    assert "docs/status.md" in README and "blocked" not in README.lower()
    assert not re.search(r"^\| *issue *\|", README, flags=re.M)  # no issue table: docs/status.md has it


def test_the_slow_list_names_tests_that_exist():
    """conftest.py's slow list stays true to the files: every module and test it names exists."""
    import ast

    import conftest

    tests = helpers.REPO / "tests"
    for module in conftest.SLOW_MODULES | set(conftest.SLOW_TESTS) | set(conftest.SLOW_FIXTURES):
        assert (tests / module).is_file(), module
    for module, names in {**conftest.SLOW_TESTS, **{m: set() for m in conftest.SLOW_FIXTURES}}.items():
        tree = ast.parse((tests / module).read_text(encoding="utf-8"))
        defined = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
        assert names <= defined, (module, sorted(names - defined))
        assert conftest.SLOW_FIXTURES.get(module, set()) <= defined, module
