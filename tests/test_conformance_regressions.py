"""Named regressions: each scenario here is a failure the conformance suite (or a
reader's report) found, written out in full, with the test that failed on the code before the fix.

docs/conformance.md lists them; tests/test_conformance.py is the property suite that finds
them.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from testudo.agents.batched import simulate_batch
from testudo.agents.precision import attack_free_floor, precision_horizon
from testudo.agents.simulate import run_once
from testudo.frontend import cli
from testudo.model.scenario import parse_scenario

EIGHT_FOLLOWERS = "".join("\n[[followers]]\nx0 = [0.5, 0.1]\ngain = {gain}\n" for _ in range(8))
# The report: a 2-state plant with an unstable A (|eig| = 1.028), C = I, h1 = 4,
# h2 = 0, eight followers in a chain, no attack. `check` and `simulate` ended in numpy's
# "LinAlgError: Last 2 dimensions of the array must be square": the precision horizon's
# Lyapunov model kept one slot of remembered noise w(k-1) when there is none (h2 = 0).
H2_ZERO = (
    """name = "h2-zero"
[run]
steps = 100
[dynamics]
A = [[0.95, 0.2], [-0.3, 1.05]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0], [0.0, 1.0]]
input_delay = 4
output_delay = 0
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[2e-3, 0.0], [0.0, 2e-3]]
[leader]
x0 = [1.0, 0.0]
"""
    + EIGHT_FOLLOWERS
    + """
[topology]
edges = [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8]]
"""
)
PRINTED = [[-0.1, -0.3]]  # the report's gains: A_x is not Schur (rho 1.147)
DESIGNED = [[-0.28294117, 4.8698375]]  # `testudo design` of the report's file: rho 0.115


def _cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def _write(tmp_path, text: str, name: str = "s.toml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def test_h2_zero_check_and_simulate_answer(tmp_path):
    path = _write(tmp_path, H2_ZERO.replace("{gain}", str(PRINTED)))
    rc, out, err = _cli(["check", path, "--json"])
    assert (rc, err) == (0, "")  # an answer: not Schur, by how much
    res = json.loads(out)
    assert res["schur"] is False and res["rho_closed_loop"] == pytest.approx(1.147, abs=1e-3)
    assert res["precision_horizon"] > 0
    rc, out, err = _cli(["simulate", path, "--json", "--steps", "40"])
    assert (rc, err) == (0, "")
    assert len(json.loads(out)["ms_consensus_error"]) == 40


def test_h2_zero_floor_model_against_monte_carlo():
    """The Lyapunov floor with no remembered noise (h2 = 0) is the loop's measured floor."""
    sc = parse_scenario(H2_ZERO.replace("{gain}", str(DESIGNED)), "h2-zero-designed.toml")
    model = attack_free_floor(sc)
    assert model is not None
    ms = simulate_batch(sc.with_overrides(steps=400), 200, frame="leader").ms.mean(axis=0)
    assert model == pytest.approx(ms[100:].mean(), rel=0.05)
    hz = precision_horizon(sc)
    assert hz.floor_model == "lyapunov" and hz.floor == model


@pytest.mark.parametrize("h2", [0, 1, 3])
def test_floor_model_is_square_for_every_output_delay(h2):
    """The model's state: N n (z_i - z_0), (N + 1) n (x^_i - z_0), (N + 1) n h2 (w history)."""
    text = H2_ZERO.replace("{gain}", str(DESIGNED)).replace(
        "output_delay = 0", f"output_delay = {h2}"
    )
    sc = parse_scenario(text, "h2.toml")
    assert np.isfinite(attack_free_floor(sc))


# Found by the generator: a leader without `input` in a plant with m = 2 inputs was refused
# ("leader.input: expected 2 numbers, got 1"): the default was the scalar 0.0.
NO_LEADER_INPUT = """
[dynamics]
A = [[0.3, -0.4], [0.4, 0.3]]
B = [[0.0, 0.0], [0.0, 0.0]]
C = [[0.0, 0.0]]
Q = [[0.0, 0.0], [0.0, 0.0]]
R = [[0.0001]]
[leader]
x0 = [0.0, 0.0]
[[followers]]
x0 = [0.0, 0.0]
gain = [[0.0, 0.0], [0.0, 0.0]]
[topology]
edges = [[0, 1]]
[protocol]
detector = "chi2"
"""


def test_omitted_leader_input_is_zero_for_any_m():
    sc = parse_scenario(NO_LEADER_INPUT, "no-input.toml")
    assert sc.leader_input.tolist() == [0.0, 0.0]


def test_a_scalar_leader_input_still_needs_one_input():
    text = NO_LEADER_INPUT.replace("x0 = [0.0, 0.0]\n[[", "x0 = [0.0, 0.0]\ninput = 0.5\n[[", 1)
    with pytest.raises(ValueError, match=r"leader\.input: expected 2 numbers, got 1"):
        parse_scenario(text, "scalar.toml")


# Found by test_every_command_answers: with the detector on, a plant whose steady-state
# Kalman filter does not exist (A = 1, C = 0: not detectable) ended `check` and `simulate`
# in scipy's "LinAlgError: Failed to find a finite solution" (agents/detector.py).
UNDETECTABLE_WITH_DETECTOR = """
[run]
steps = 5
[dynamics]
A = [[1.0]]
B = [[0.0]]
C = [[0.0]]
Q = [[0.0]]
R = [[0.0001]]
[leader]
x0 = [0.0]
[[followers]]
x0 = [0.0]
gain = [[0.0]]
[[followers]]
x0 = [0.0]
gain = [[0.0]]
[topology]
edges = [[0, 1], [0, 2]]
[protocol]
detector = "chi2"
"""


@pytest.mark.parametrize("command", ["check", "simulate"])
def test_detector_without_a_steady_state_filter_is_one_line(tmp_path, command):
    path = _write(tmp_path, UNDETECTABLE_WITH_DETECTOR)
    rc, out, err = _cli([command, path, "--json"])
    assert (rc, out) == (2, "")
    assert err.count("\n") == 1 and err.startswith(f"testudo: error: {path}: protocol.detector:")
    assert "no stabilising solution" in err


def test_without_the_detector_the_same_plant_gets_an_answer(tmp_path):
    """The refusal is the detector's: Theorem 1 and the simulation still answer without it."""
    path = _write(tmp_path, UNDETECTABLE_WITH_DETECTOR.replace('detector = "chi2"', ""))
    rc, out, _ = _cli(["check", path, "--json"])
    assert rc == 0 and json.loads(out)["observer_schur"] is False
    rc, out, _ = _cli(["simulate", path, "--json"])
    assert rc == 0 and json.loads(out)["ms_consensus_error"] == [0.0] * 5


# Found by test_every_command_answers: `sweep` with the default --frame auto on an unstable
# plant with an injection (the per-agent loop) picked the leader frame, then refused it:
# "sweep: --frame leader: this scenario runs on the per-agent loop, absolute only".
INJECTED_UNSTABLE = """
[run]
steps = 10
[dynamics]
A = [[1.1]]
B = [[1.0]]
C = [[1.0]]
Q = [[1e-3]]
R = [[1e-3]]
[leader]
x0 = [1.0]
[[followers]]
x0 = [0.0]
gain = [[0.5]]
[topology]
edges = [[0, 1]]
[[attack.inject]]
value = [0.1]
"""


def test_sweep_auto_frame_is_absolute_on_the_per_agent_loop(tmp_path):
    path = _write(tmp_path, INJECTED_UNSTABLE)
    argv = ["sweep", path, "--json", "--alpha", "0,0.5", "--max-burst", "1", "--runs", "2"]
    rc, out, err = _cli(argv)
    assert (rc, err) == (0, "")
    assert json.loads(out)["frame"] == "absolute"
    rc, _, err = _cli([*argv, "--frame", "leader"])  # asked for: still refused, in one line
    assert rc == 2 and "--frame leader: this scenario runs on the per-agent loop" in err


def test_detector_refuses_a_riccati_solution_that_does_not_stabilise(tmp_path):
    """Found by test_every_command_answers: A = 1, C = 1, Q = 0. scipy returns P = 0, whose
    gain K = 0 leaves the filter's error at rho 1: `check` then died in the detector's
    closed form (a singular Lyapunov equation, agents/estimation.py)."""
    text = UNDETECTABLE_WITH_DETECTOR.replace("C = [[0.0]]", "C = [[1.0]]")
    path = _write(tmp_path, text)
    rc, out, err = _cli(["check", path, "--json"])
    assert (rc, out) == (2, "") and "protocol.detector:" in err and err.count("\n") == 1


# Found by the suite (TESTUDO_CONFORMANCE=4): the Bernoulli DoS with scope "link" and any
# receiver-scoped fault model (here a Gilbert-Elliott chain; a budget did it too) ended
# `check` (its Monte Carlo of R runs) and `simulate` in "ValueError: non-broadcastable output
# operand": with link scope the receivers' hits were one row for all runs (agents/dos.py).
LINK_SCOPE_AND_A_RECEIVER_MODEL = """
[run]
steps = 5
[dynamics]
A = [[0.5, 0.0], [0.0, 0.5]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[1e-4]]
[leader]
x0 = [1.0, 0.0]
[[followers]]
x0 = [0.0, 0.0]
gain = [[0.1, 0.2]]
[[followers]]
x0 = [0.0, 0.0]
gain = [[0.1, 0.2]]
[topology]
edges = [[0, 1], [1, 2], [2, 1]]
[attack]
probability = 0.3
max_burst = 2
scope = "link"
[[attack.windows]]
agents = [1]
start = 0
stop = 2
[[attack.markov]]
mean_burst = 2.0
mean_loss = 0.4
"""


def test_link_scope_with_a_receiver_model_in_every_engine(tmp_path):
    sc = parse_scenario(LINK_SCOPE_AND_A_RECEIVER_MODEL, "link.toml").with_overrides(steps=40)
    batch = simulate_batch(sc, 3, trajectories=True)
    for r in range(3):
        ref = run_once(sc, run=r)
        np.testing.assert_array_equal(batch.attacked[r], ref.attacked)
        np.testing.assert_allclose(batch.x[r], ref.x, rtol=1e-12, atol=1e-12)
    assert ref.attacked[:2, 1].all()  # the window on agent 1, steps 0 and 1
    assert batch.attacked[:, 2:].any() and batch.dropped.sum() > 0
    path = _write(tmp_path, LINK_SCOPE_AND_A_RECEIVER_MODEL)
    rc, out, err = _cli(["check", path, "--json"])
    assert (rc, err) == (0, "") and json.loads(out)["attack_ms_growth"] is not None


def test_run_refuses_an_unsupported_detector_before_starting_a_process(tmp_path):
    """Found by test_run_equals_simulate_on_generated_scenarios: the launcher started the
    run, the agent process refused the detector, and `run` ended with exit 1 ("agent/3
    exited with status 2 while the run started")."""
    path = _write(tmp_path, UNDETECTABLE_WITH_DETECTOR)
    rc, out, err = _cli(["run", path, "--no-dashboard", "--out", str(tmp_path / "run")])
    assert (rc, out) == (2, "") and err.count("\n") == 1
    assert err.startswith(f"testudo: error: {path}: protocol.detector:")
    assert not (tmp_path / "run").exists()  # refused before anything was made
