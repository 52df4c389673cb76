"""Random and mutated scenario files: every failure is one ScenarioError line, exit status 2.

It found that NaN or infinity as an edge's agent id escaped the loader as ValueError /
OverflowError (fixed in testudo/model/scenario.py `_edges`).

Hypothesis runs derandomized with no example database, so each run tries the same files.
"""

from __future__ import annotations

import contextlib
import io
import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from testudo.frontend import cli
from testudo.model.scenario import Scenario, ScenarioError, parse_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
SHIPPED = sorted(p.read_text() for p in SCENARIOS.glob("*.toml"))
FUZZ = settings(
    max_examples=200,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
# The CLI runs Theorem 1 (or a simulation) on every file that loads, ~0.2 s each on this
# machine: fewer examples there, the loader itself takes the full 200.
FUZZ_CLI = settings(FUZZ, max_examples=50)
NUMBER = re.compile(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?(?![\w.])")
WEIRD = [
    "0", "-1", "1e308", "-1e308", "1e-320", "nan", "inf", "-inf", "99999999999999999999",
    '"x"', "[]", "[[]]", "[1]", "[[1, 2], [3]]", "true", "{}", "0.5", "2", "-0.0", "3.0e5",
]  # fmt: skip


@st.composite
def mutated(draw) -> str:
    """A shipped scenario with one to three edits: numbers, lines, characters, truncation."""
    text = draw(st.sampled_from(SHIPPED))
    for _ in range(draw(st.integers(1, 3))):
        lines = text.splitlines()
        kind = draw(st.sampled_from(["number", "number", "drop", "dup", "char", "cut"]))
        if kind == "number" and (spots := list(NUMBER.finditer(text))):
            m = spots[draw(st.integers(0, len(spots) - 1))]
            text = text[: m.start()] + draw(st.sampled_from(WEIRD)) + text[m.end() :]
        elif kind == "drop" and lines:
            del lines[draw(st.integers(0, len(lines) - 1))]
            text = "\n".join(lines)
        elif kind == "dup" and lines:
            i = draw(st.integers(0, len(lines) - 1))
            lines.insert(i, lines[i])
            text = "\n".join(lines)
        elif kind == "char" and text:
            i = draw(st.integers(0, len(text) - 1))
            text = text[:i] + draw(st.sampled_from("[]{}=,\"'#\n0-.x")) + text[i + 1 :]
        elif text:
            text = text[: draw(st.integers(0, len(text)))]
    return text


ANY_FILE = st.one_of(
    mutated(),
    st.text(max_size=300),
    st.binary(max_size=200).map(lambda b: b.decode("latin-1")),
)


def _parse(text: str) -> Scenario | None:
    try:
        return parse_scenario(text, "fuzz.toml")
    except ScenarioError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.startswith("fuzz.toml: "), msg
        return None


def _cli(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, err.getvalue()


@FUZZ
@given(ANY_FILE)
def test_loader_raises_only_one_line_scenario_errors(text: str) -> None:
    _parse(text)


@pytest.mark.slow
@pytest.mark.parametrize("command", [["check", "--json"], ["simulate", "--steps", "3", "--json"]])
@FUZZ_CLI
@given(text=mutated())
def test_cli_fails_with_one_line_and_status_2(command: list[str], text: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.toml"
        path.write_text(text, encoding="utf-8")
        argv = [command[0], str(path), *command[1:]]
        rc, err = _cli(argv)
    loaded = _parse(text)
    if loaded is None:
        assert rc == 2, (rc, err)
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("testudo: error: "), err
    else:
        assert loaded is not None and rc in (0, 1), (rc, err)


@pytest.mark.slow
def test_a_shipped_file_passes_both_ways() -> None:
    """The property above is not vacuous: a valid file loads and the CLI accepts it."""
    path = SCENARIOS / "formation-wedge.toml"
    assert _parse(path.read_text()) is not None
    rc, err = _cli(["check", str(path)])
    assert rc in (0, 1) and err == ""
