"""The docs run: every ```python block of README.md and docs/*.md, and every shell block marked
```sh example, so a doc cannot drift from the code.

A Python block runs on its own (its own namespace) in an empty folder; a shell example runs
under bash -e there, with this venv's `testudo` first on PATH. Other shell blocks (a run over
two hosts, a long benchmark) are shown, not run: mark only fast, self-contained ones.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from testudo.frontend import cli

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\S*)( example)?[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)


def blocks(kind: str) -> list[tuple[str, str]]:
    """(file:line, code) of every block of `kind`: "python", or "sh example"."""
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            lang, example, code = m[1], m[2], m[3]
            if (kind == "python" and lang == "python") or (
                kind == "sh example" and lang in ("sh", "bash") and example
            ):
                line = text.count("\n", 0, m.start()) + 1
                out.append((f"{path.relative_to(ROOT)}:{line}", code))
    return out


def _run_python(code: str, where: str) -> dict:
    namespace: dict = {"__name__": "__doc_block__"}
    exec(compile(code, where, "exec"), namespace)
    return namespace


SLOW_BLOCKS = ("README.md:85", "docs/python.md:69")  # tens of seconds each: not in make check
STARTS_PROCESSES = ("ProcessPoolExecutor(", "LocalCluster(")  # a block with one: marked process


def _marks(where: str, code: str) -> list[pytest.MarkDecorator]:
    marks = [pytest.mark.slow] if where in SLOW_BLOCKS else []
    return marks + ([pytest.mark.process] if any(s in code for s in STARTS_PROCESSES) else [])


def test_the_blocks_marked_slow_are_blocks():
    """SLOW_BLOCKS name blocks by line: an edit above one moves it."""
    where = {w for w, _c in blocks("python")}
    assert set(SLOW_BLOCKS) <= where, sorted(set(SLOW_BLOCKS) - where)


@pytest.mark.parametrize(
    ("where", "code"),
    [pytest.param(w, c, marks=_marks(w, c), id=w) for w, c in blocks("python")],
)
def test_python_block_runs(where, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _run_python(code, where)


@pytest.mark.process
@pytest.mark.parametrize(
    ("where", "code"), blocks("sh example"), ids=[w for w, _c in blocks("sh example")]
)
def test_shell_example_runs(where, code, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    out = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert out.returncode == 0, f"{where}: exit {out.returncode}\n{out.stdout}\n{out.stderr}"


def test_there_are_blocks_of_both_kinds():
    assert len(blocks("python")) >= 4 and len(blocks("sh example")) >= 2


@pytest.mark.slow
def test_the_python_study_gives_the_sweep_commands_numbers(tmp_path, monkeypatch, capsys):
    """docs/python.md's parameter study against `testudo sweep --json` on the same grid."""
    (study,) = [c for w, c in blocks("python") if w.startswith("docs/python.md") and "bursts" in c]
    monkeypatch.chdir(tmp_path)
    ns = _run_python(study, "docs/python.md")
    assert (tmp_path / "noise-floor-over-d.png").stat().st_size > 10_000
    grid = ",".join(str(d) for d in ns["bursts"])
    for i, (label, sc) in enumerate(ns["studies"].items()):
        path = tmp_path / f"study-{i}.toml"
        path.write_text(sc.to_toml())
        capsys.readouterr()
        argv = ["sweep", str(path), "--alpha", "0.7", "--max-burst", grid, "--runs", "40",
                "--modes", "predict", "--json"]  # fmt: skip
        assert cli.main(argv) == 0
        printed = json.loads(capsys.readouterr().out)["modes"]["predict"]["noise_floor"][0]
        np.testing.assert_array_equal(ns["floors"][label], np.array(printed, dtype=float))
    # the smaller gains leave a higher floor at every burst bound, and longer bursts raise it
    low, high = ns["floors"].values()
    assert np.all(high > low) and np.all(np.diff(low) > 0)
