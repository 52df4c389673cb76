"""Conformance over the scenario space: every valid scenario gets an answer.

Each property runs on scenarios drawn by tests/strategies.py (derandomized, no example
database, a bounded number of examples), as PettingZoo's api_test runs one set of checks on
every environment. docs/conformance.md lists the space, the properties and their run time;
every failure found here is a named test in tests/test_conformance_regressions.py.

TESTUDO_CONFORMANCE=N multiplies every example count by N (a deeper search by hand; the
suite's time budget holds for N = 1).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import re
import signal
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, assume, event, given, settings
from hypothesis import strategies as st
from strategies import GENERATED, Space, scenario_dicts, scenario_texts, scenarios, to_toml
from test_attack_runtime import by_step
from test_runtime import assert_same_states, finish, launch, read_mcap, states
from test_scenario_fuzz import NUMBER, WEIRD

from testudo.agents.batched import batchable, simulate_batch, users_code
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.precision import precision_horizon
from testudo.agents.simulate import run_once
from testudo.frontend import cli
from testudo.model.scenario import (
    Scenario,
    ScenarioError,
    find_scenario,
    load_scenario,
    parse_scenario,
)
from testudo.network.simulated import record_run

SCALE = int(os.environ.get("TESTUDO_CONFORMANCE", "1"))


def bounded(examples: int) -> settings:
    return settings(
        max_examples=examples * SCALE,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def answer(argv: list[str]) -> tuple[int, str, str]:
    """`testudo ARGV` in process: (status, stdout, stderr). An exception escaping main fails."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


# The cases testudo does not support, each refused in one line (docs/conformance.md). A valid
# scenario that ends in exit 2 for any other reason fails the suite.
UNSUPPORTED = (
    r"protocol\.detector: the chi-square test needs the steady-state Kalman filter",
    r"--frame leader: not with deception attacks or the detector",
    # design --attacks: the exact second moments cover chains per receiver only
    r"--attacks: .* has no Bernoulli attack \(attack\.probability = 0\) and no",
    r"--attacks: the exact attacked growth covers 'predict' compensation and receiver-scope",
    # check --worst-case: bursts of at most d on the built-in loop, within the exact sizes
    r"--worst-case: .*: the worst case is unbounded: ",
    r"--worst-case: .*: the worst case covers the built-in loop under bursts of at most d",
    r"--worst-case: .*: too large for the worst case: \d+ modes \(limit \d+\) and \d+ states",
    r"--worst-case: .*: no steady-state Kalman gain",
    r"--worst-case: .*: \[\[attack\.budget\]\] .* has (scope|start/stop)",
    r"--worst-case: .*: too large for the worst case: (more than \d+ states of one unit|\d+ "
    r"modes of the bursts and budgets)",
)


def assert_answer(argv: list[str], *, valid: bool = True) -> dict | None:
    """Exit 0 or 1 with one JSON document on stdout, or exit 2 with one short line (for a
    `valid` scenario only one of the UNSUPPORTED cases)."""
    rc, out, err = answer(argv)
    assert "Traceback" not in out + err, err
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("testudo: error: "), err
        assert len(lines[0]) < 400, lines[0]
        if valid:
            assert any(re.search(u, lines[0]) for u in UNSUPPORTED), lines[0]
        return None
    assert rc in (0, 1), (rc, err)
    return json.loads(out)


def written(directory: str, text: str) -> str:
    path = Path(directory) / GENERATED
    path.write_text(text, encoding="utf-8")
    return str(path)


SMALL = Space(max_followers=5, steps=(5, 25))


def commands_answer(path: str, *, steps: int | None = None, robust: bool = True) -> None:
    """check, design (and design --attacks when `robust`), simulate, sweep (one small grid)
    and analyze of a simulate --record each answer (assert_answer); `steps` overrides
    run.steps where a command takes --steps."""
    more = [] if steps is None else ["--steps", str(steps)]
    sc = load_scenario(path).with_overrides(steps=steps)
    got = assert_answer(["check", path, "--json"])
    assert got is None or got["scenario"] == sc.name
    got = assert_answer(["check", path, "--json", "--worst-case", "--cycle-length", "4"])
    if got is not None:
        wc = got["worst_case"]
        assert wc["rho_up"] >= wc["rho_low"] >= 0 and wc["cycle_length_max"] <= 4
        assert wc["kind"] in ("stable", "broken", "undecided")
    assert_answer(["design", path, "--json"])
    if robust:  # minutes on a large fleet (formation-wedge: over 10), a second on these
        assert_answer(["design", path, "--json", "--attacks"])
    got = assert_answer(["simulate", path, "--json", "--runs", "2", *more])
    assert got is None or len(got["ms_consensus_error"]) == sc.run.steps
    grid = ["--alpha", "0,0.5", "--max-burst", "1", "--runs", "2", *more]
    got = assert_answer(["sweep", path, "--json", *grid])
    assert got is None or len(got["modes"]) == 3
    with tempfile.TemporaryDirectory() as d:
        rec = str(Path(d) / "sim.mcap")
        if assert_answer(["simulate", path, "--json", "--record", rec, *more]) is not None:
            assert assert_answer(["analyze", rec, "--json"]) is not None


def _scale(a: np.ndarray) -> np.ndarray:
    """[step] the largest |entry| of a trajectory at each step (at least 1)."""
    return np.maximum(1.0, np.abs(np.nan_to_num(a, nan=0.0, posinf=0.0)).max(axis=(1, 2)))


def engines_agree(sc: Scenario, *, runs: int = 2) -> None:
    """The batched engine equals the per-agent loop to 1e-12 of the states' size, step by
    step, wherever it runs; where it does not, `simulate --engine batched` says why in one
    line."""
    if users_code(sc):
        return  # the batched engine runs only the built-in (9), attacks and plug-ins with
        # decide_batch; simulate says so
    if not batchable(sc):
        with tempfile.TemporaryDirectory() as d:
            rc, out, err = answer(["simulate", written(d, sc.text), "--engine", "batched"])
        assert (rc, out) == (2, "") and err.count("\n") == 1, err
        assert "--engine batched: has no deception attacks nor detector" in err
        return
    batch = simulate_batch(sc, runs, trajectories=True)
    for r in range(runs):
        ref = run_once(sc, run=r)
        for field in ("x", "z", "x_hat", "u"):
            want, got = getattr(ref, field), getattr(batch, field)[r]
            tol = 1e-12 * _scale(want)[:, None, None]
            with np.errstate(invalid="ignore"):
                bad = ~(np.abs(got - want) <= tol) & ~(np.isnan(got) & np.isnan(want))
            assert not bad.any(), (field, np.argwhere(bad)[:3])
        np.testing.assert_array_equal(batch.attacked[r], ref.attacked)
        np.testing.assert_array_equal(batch.dropped[r], ref.dropped)


def frames_horizon(sc: Scenario) -> int:
    """The steps over which the two frames can be compared: up to the precision horizon K,
    and none where the leader frame does not run (deception, detector, an own controller)."""
    if not batchable(sc) or users_code(sc) or sc.attack.plugin:  # plug-ins see absolute x
        return 0
    K = precision_horizon(sc).step
    return sc.run.steps if K is None else min(K, sc.run.steps)


def frames_agree(sc: Scenario) -> None:
    """x_i - x_0 (absolute) is x_i (leader frame), x^_i - z_0 is x^_i, and the consensus
    errors agree, at every step before the precision horizon K (agents/precision.py), to
    1e-9 of the largest number so far (the leader frame runs without deception and detector,
    and only the built-in protocol (9); a plug-in attacker sees absolute states: those
    scenarios are left out)."""
    T = frames_horizon(sc)
    if T == 0:
        return
    a = run_once(sc, frame="absolute")
    b = run_once(sc, frame="leader")
    # z and x^ can be far larger than x (B_bar = A^-h1 B with a stable A: 0.375^-5 = 134)
    size = np.maximum(_scale(a.x[:T]), np.maximum(_scale(a.z[:T]), _scale(a.x_hat[:T])))
    X = np.maximum.accumulate(size)
    tol = 1e-9 * X[:, None, None]
    assert np.all(np.abs((a.x - a.x[:, :1])[:T] - b.x[:T]) <= tol)
    assert np.all(np.abs((a.x_hat - a.z[:, :1])[:T] - b.x_hat[:T]) <= tol)
    f = offsets_of(sc)
    ea, eb = np.sqrt(consensus_error(a.z, f)[:T]), np.sqrt(consensus_error(b.z, f)[:T])
    assert np.all(np.abs(ea - eb) <= 1e-9 * X * np.sqrt(sc.n_followers))


@pytest.mark.slow
@bounded(15)
@given(text=scenario_texts(SMALL))
def test_every_command_answers(text: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        commands_answer(written(d, text))


@pytest.mark.slow
@bounded(40)
@given(sc=scenarios(Space(steps=(5, 30))))
def test_batched_engine_equals_the_per_agent_loop(sc: Scenario) -> None:
    assume(sc.controller is None)  # the batched engine runs only the built-in (9)
    engines_agree(sc)


@pytest.mark.slow
@bounded(40)
@given(sc=scenarios(Space(steps=(5, 30), deception=False)))
def test_leader_frame_equals_the_absolute_frame_before_the_horizon(sc: Scenario) -> None:
    assume(frames_horizon(sc) > 0)
    frames_agree(sc)


# Your own scenarios through the same checks: TESTUDO_CONFORMANCE_FILES=a.toml:b.toml
# (os.pathsep between them); by default one shipped scenario. 30 steps each.
OWN = os.environ.get("TESTUDO_CONFORMANCE_FILES", "formation-wedge").split(os.pathsep)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", OWN)
def test_your_scenario_conforms(scenario: str) -> None:
    path = str(find_scenario(scenario))
    commands_answer(path, steps=30, robust=False)
    sc = load_scenario(path).with_overrides(steps=30)
    engines_agree(sc)
    frames_agree(sc)


MUTATIONS = ("delay", "shape_A", "gain", "edge", "probability", "unknown", "R", "offset")


def _mutate(d: dict, kind: str, i: int) -> tuple[dict, str] | None:
    """One bad key in a valid file: (the file, the key the refusal must name), or None when
    this file has no such spot."""
    dyn, N = d["dynamics"], len(d["followers"])
    n = len(dyn["A"])
    if kind == "delay":
        dyn[("input_delay", "output_delay")[i % 2]] = -1 - i
        return d, r"dynamics\.(input|output)_delay: must be >= 0"
    if kind == "shape_A":
        dyn["A"] = [[*row, 0.5] for row in dyn["A"]]
        return d, r"dynamics\.A: must be square"
    if kind == "gain":
        f = d["followers"][i % N]
        f["gain"] = [*f["gain"], f["gain"][0]]
        return d, rf"followers\[{i % N}\]\.gain: expected a"
    if kind == "edge":
        d["topology"]["edges"].append([0, N + 1 + i])
        return d, rf"topology\.edges\[{len(d['topology']['edges']) - 1}\]: names agent"
    if kind == "probability":
        d.setdefault("attack", {})["probability"] = 1.0 + (i + 1) / 10
        return d, r"attack\.probability: .*less than or equal to 1"
    if kind == "unknown":
        d["dynamics"]["typo_key"] = 1
        return d, r"dynamics\.typo_key: unknown key"
    if kind == "R":
        dyn["R"] = [[-v for v in row] for row in dyn["R"]]
        return d, r"dynamics\.R: must be positive definite"
    A = np.array(dyn["A"])
    f = np.zeros(n)
    f[i % n] = 1.0
    if np.abs((A - np.eye(n)) @ f).max() <= 1e-6:
        return None  # A moves nothing along e_c: this offset is feasible
    d["followers"][0]["offset"] = f.tolist()
    return d, r"followers\[0\]\.offset: infeasible formation offset"


@bounded(30)
@given(
    d=scenario_dicts(Space(steps=(5, 10))),
    kind=st.sampled_from(MUTATIONS),
    i=st.integers(0, 7),
)
def test_bad_keys_in_generated_files_are_refused_in_one_line(d: dict, kind: str, i: int) -> None:
    bad = _mutate(d, kind, i)
    assume(bad is not None)
    d, key = bad
    text = to_toml(d)
    with pytest.raises(ScenarioError, match=rf"^{GENERATED}: {key}") as exc:
        parse_scenario(text, GENERATED)
    assert "\n" not in str(exc.value)
    with tempfile.TemporaryDirectory() as tmp:
        p = written(tmp, text)
        for command in (["check", p], ["simulate", p, "--json"]):
            rc, out, err = answer(command)
            assert (rc, out) == (2, "") and err.count("\n") == 1, err
            assert re.search(key, err), err


# `run` against `simulate`: a handful of cyclic graphs under attack, 30 steps each, over Zenoh.
# No shrinking (each example is a multi-process run): a failure prints the generated file.
_RUN_IDS = itertools.count()
RUN = Space(max_n=3, max_followers=4, steps=(30, 30), attacks=True, cycles=True)


@pytest.mark.zenoh
@settings(bounded(4), phases=(Phase.generate,))
@given(text=scenario_texts(RUN), packed=st.booleans())
def test_run_equals_simulate_on_generated_scenarios(text: str, packed: bool) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(written(d, text))
        sc = parse_scenario(text, str(path))
        assert any(e.sender > e.receiver > 0 for e in sc.edges)  # a cycle among followers
        extra = ["--agents-per-process", "2"] if packed else []
        proc = launch(path, Path(d) / "run", f"conformance{next(_RUN_IDS)}", *extra)
        try:
            out = finish(proc, timeout=120)
        finally:
            if proc.poll() is None:  # the launcher stops its children on SIGINT
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=30)
        kinds = sorted(k for k, v in (sc.attack.__dict__.items()) if v and k != "scope")
        event(f"run: exit {proc.returncode}, {sc.n_followers} followers, packed {packed}, "
              f"attack {kinds}")  # fmt: skip
        if proc.returncode == 2:  # an unsupported case: one line, as from simulate
            assert any(re.search(u, out) for u in UNSUPPORTED), out
            return
        assert proc.returncode == 0, out
        got = read_mcap(Path(d) / "run" / "run.mcap")
        record_run(sc, Path(d) / "sim.mcap")
        want = read_mcap(Path(d) / "sim.mcap")
    assert_same_states(states(got), states(want))
    assert by_step(got, ("proxy", "step")) == by_step(want, ("proxy", "step"))


@st.composite
def edited(draw) -> str:
    """A generated file with one to three random edits (numbers, lines, characters, a cut),
    as tests/test_scenario_fuzz.py makes of the shipped ones."""
    text = to_toml(draw(scenario_dicts(Space(steps=(5, 10)))))
    for _ in range(draw(st.integers(1, 3))):
        lines = text.splitlines()
        kind = draw(st.sampled_from(["number", "number", "drop", "dup", "char", "cut"]))
        if kind == "number" and (spots := list(NUMBER.finditer(text))):
            m = spots[draw(st.integers(0, len(spots) - 1))]
            text = text[: m.start()] + draw(st.sampled_from(WEIRD)) + text[m.end() :]
        elif kind in ("drop", "dup") and lines:
            i = draw(st.integers(0, len(lines) - 1))
            lines[i : i + 1] = [] if kind == "drop" else [lines[i], lines[i]]
            text = "\n".join(lines)
        elif kind == "char" and text:
            i = draw(st.integers(0, len(text) - 1))
            text = text[:i] + draw(st.sampled_from("[]{}=,\"'#\n0-.x")) + text[i + 1 :]
        elif text:
            text = text[: draw(st.integers(0, len(text)))]
    return text


@pytest.mark.slow
@bounded(150)
@given(text=edited())
def test_edited_generated_files_load_or_fail_in_one_line(text: str) -> None:
    """The loader on randomly edited generated files: a Scenario, or one ScenarioError line
    naming the file (the CLI's side of it is test_scenario_fuzz's, on the shipped files)."""
    try:
        parse_scenario(text, GENERATED)
    except ScenarioError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(f"{GENERATED}: "), str(exc)
