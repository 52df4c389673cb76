"""Theorem 1 quantities (agents/theory.py) against independent computations, and `testudo check`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.linalg

from testudo.agents.dos import AttackModel, effective_attack_rate
from testudo.agents.observer import Observer
from testudo.agents.theory import (
    _riccati_doubling,
    check_theorem1,
    interaction_matrix,
    steady_state_kalman,
)
from testudo.agents.transform import DelayFreeTransform
from testudo.frontend.cli import main
from testudo.model.scenario import load_scenario, parse_scenario


def _fmt(M) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in M) + "]"


def random_scenario_text(
    rng: np.random.Generator, *, n: int, m: int, l: int, N: int, common: bool
) -> str:
    """A random scenario: a spanning tree from the leader plus extra edges, random gains."""
    while True:
        A = rng.normal(size=(n, n)) / math.sqrt(n) + 0.3 * np.eye(n)
        if abs(np.linalg.det(A)) > 0.2:
            break
    Wq = rng.normal(size=(n, n))
    Wr = rng.normal(size=(l, l))
    edges = [
        [int(rng.integers(0, i)), i, round(float(rng.uniform(0.5, 2.0)), 3)]
        for i in range(1, N + 1)
    ]
    for _ in range(N):
        s, r = (int(v) for v in rng.integers(1, N + 1, size=2))
        if s != r and not any(e[0] == s and e[1] == r for e in edges):
            edges.append([s, r, round(float(rng.uniform(0.2, 1.5)), 3)])
    G = rng.normal(size=(m, n)) * 0.3
    lines = [
        "[run]\nsteps = 10\n",
        "[dynamics]",
        f"A = {_fmt(A)}",
        f"B = {_fmt(rng.normal(size=(n, m)))}",
        f"C = {_fmt(rng.normal(size=(l, n)))}",
        f"input_delay = {int(rng.integers(0, 4))}",
        f"output_delay = {int(rng.integers(0, 4))}",
        f"Q = {_fmt(0.01 * Wq @ Wq.T + 1e-3 * np.eye(n))}",
        f"R = {_fmt(0.01 * Wr @ Wr.T + 1e-3 * np.eye(l))}",
        "[leader]",
        f"x0 = {rng.normal(size=n).tolist()}",
        f"input = {rng.normal(size=m).tolist()}",
    ]
    for _ in range(N):
        gain = G if common else rng.normal(size=(m, n)) * 0.3
        lines += ["[[followers]]", f"x0 = {rng.normal(size=n).tolist()}", f"gain = {_fmt(gain)}"]
    lines += ["[topology]", f"edges = {edges}"]
    lines += ["[attack]", "probability = 0.4", "max_burst = 3"]
    return "\n".join(lines) + "\n"


def _bars(sc):
    """B_bar, C_bar by repeated solves (not matrix powers of an inverse)."""
    A = np.array(sc.dynamics.A)
    B_bar, C_bar_t = np.array(sc.dynamics.B), np.array(sc.dynamics.C).T
    for _ in range(sc.dynamics.h1):
        B_bar = np.linalg.solve(A, B_bar)
    for _ in range(sc.dynamics.h2):
        C_bar_t = np.linalg.solve(A.T, C_bar_t)
    return A, B_bar, C_bar_t.T


def _laplacian_plus_b(sc) -> np.ndarray:
    """L + diag(b) from the edge list directly."""
    N = sc.n_followers
    H = np.zeros((N, N))
    for e in sc.edges:
        H[e.receiver - 1, e.receiver - 1] += e.weight
        if e.sender > 0:
            H[e.receiver - 1, e.sender - 1] -= e.weight
    return H


def _riccati_iteration(A, C, Q, R, iters=20000, tol=1e-15):
    P = np.eye(A.shape[0])
    for _ in range(iters):
        S = C @ P @ C.T + R
        P_next = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(S, C @ P @ A.T) + Q
        if np.max(np.abs(P_next - P)) < tol * max(1.0, np.max(np.abs(P))):
            P = P_next
            break
        P = P_next
    return P, P @ C.T @ np.linalg.inv(C @ P @ C.T + R)


@pytest.mark.parametrize("seed", range(8))
def test_closed_loop_matrix_common_gain_matches_kron(seed):
    rng = np.random.default_rng(seed)
    n, m, l = (int(v) for v in rng.integers(1, 4, size=3))
    N = int(rng.integers(2, 6))
    sc = parse_scenario(random_scenario_text(rng, n=n, m=m, l=l, N=N, common=True))
    A, B_bar, C_bar = _bars(sc)
    G = np.array(sc.agents[1].gain)
    H = _laplacian_plus_b(sc)
    Ax = np.kron(np.eye(N), A) - np.kron(H, B_bar @ G)
    res = check_theorem1(sc)
    np.testing.assert_allclose(res.B_bar, B_bar, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.C_bar, C_bar, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.A_x, Ax, rtol=1e-9, atol=1e-10)
    assert res.rho_closed_loop == pytest.approx(max(abs(np.linalg.eigvals(Ax))), rel=1e-6)
    np.testing.assert_allclose(interaction_matrix(sc), H, atol=1e-12)
    # The spectrum of A_x is the union of those of A - lambda_j B_bar G (a second check).
    lam = np.linalg.eigvals(H)
    rho_union = max(max(abs(np.linalg.eigvals(A - z * B_bar @ G))) for z in lam)
    assert res.rho_closed_loop == pytest.approx(rho_union, rel=1e-6)


@pytest.mark.parametrize("seed", range(8))
def test_closed_loop_matrix_per_follower_gains(seed):
    rng = np.random.default_rng(100 + seed)
    n, m, l = (int(v) for v in rng.integers(1, 4, size=3))
    N = int(rng.integers(2, 6))
    sc = parse_scenario(random_scenario_text(rng, n=n, m=m, l=l, N=N, common=False))
    A, B_bar, _ = _bars(sc)
    BG = np.zeros((N * n, N * n))
    for i, agent in enumerate(sc.agents[1:]):
        BG[i * n : (i + 1) * n, i * n : (i + 1) * n] = B_bar @ agent.gain
    Ax = np.kron(np.eye(N), A) - BG @ np.kron(_laplacian_plus_b(sc), np.eye(n))
    res = check_theorem1(sc)
    np.testing.assert_allclose(res.A_x, Ax, rtol=1e-9, atol=1e-10)
    assert res.rho_closed_loop == pytest.approx(max(abs(np.linalg.eigvals(Ax))), rel=1e-6)
    assert res.schur == (res.rho_closed_loop < 1 and res.rho_observer < 1)


@pytest.mark.parametrize("seed", range(6))
def test_kalman_gain_matches_riccati_iteration(seed):
    rng = np.random.default_rng(200 + seed)
    n, l = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    sc = parse_scenario(random_scenario_text(rng, n=n, m=1, l=l, N=2, common=True))
    A, _, C_bar = _bars(sc)
    P, K = _riccati_iteration(A, C_bar, np.array(sc.dynamics.Q), np.array(sc.dynamics.R))
    res = check_theorem1(sc)
    np.testing.assert_allclose(res.P, P, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(res.K, K, rtol=1e-8, atol=1e-10)
    rho_obs = max(abs(np.linalg.eigvals(A - K @ C_bar @ A)))
    assert res.rho_observer == pytest.approx(rho_obs, rel=1e-8)


def test_riccati_doubling_equals_the_qz_solver(scenario_dir):
    """steady_state_kalman's doubling against scipy.linalg.solve_discrete_are (QZ): every
    shipped scenario and seeded random systems; where it fails its own residual, the QZ
    solver answers (an undetectable pair: neither)."""
    rng = np.random.default_rng(7)
    cases = []
    for path in sorted(scenario_dir.glob("*.toml")):
        dyn = load_scenario(path).dynamics
        cases.append((np.array(dyn.A), DelayFreeTransform(dyn).C_bar, np.array(dyn.Q),
                      np.array(dyn.R)))  # fmt: skip
    for _ in range(50):
        n, l = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        G, H = rng.standard_normal((n, n)), rng.standard_normal((l, l))
        cases.append((rng.standard_normal((n, n)), rng.standard_normal((l, n)),
                      G @ G.T + 1e-3 * np.eye(n), H @ H.T + 1e-3 * np.eye(l)))  # fmt: skip
    for A, C, Q, R in cases:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
        assert _riccati_doubling(A, C, Q, R) is not None
        K, P2 = steady_state_kalman(A, C, Q, R)
        np.testing.assert_allclose(P2, P, rtol=1e-9, atol=1e-12 * np.abs(P).max())
        np.testing.assert_allclose(K, P @ C.T @ np.linalg.inv(C @ P @ C.T + R), rtol=1e-9)
    undetectable = (np.diag([1.5, 2.0]), np.array([[1.0, 0.0]]), 1e-3 * np.eye(2), np.eye(1))
    assert _riccati_doubling(*undetectable) is None
    with pytest.raises((np.linalg.LinAlgError, ValueError)):
        steady_state_kalman(*undetectable)


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_observer_gain_converges_to_dare_gain(scenario_dir, name):
    from testudo.model.scenario import load_scenario

    sc = load_scenario(scenario_dir / f"{name}.toml")
    res = check_theorem1(sc)
    obs = Observer(sc.dynamics, res.B_bar, res.C_bar, np.zeros(sc.dynamics.n))
    zero_y, zero_u = np.zeros(sc.dynamics.l), np.zeros(sc.dynamics.m)
    for _ in range(400):  # the same order as agents/core: update at k, then predict
        obs.update(zero_y)
        obs.predict(zero_u)
    np.testing.assert_allclose(obs.K, res.K, rtol=0, atol=1e-8)


def test_undetectable_pair_reports_no_kalman_gain():
    text = """
[dynamics]
A = [[1.5, 0.0], [0.0, 2.0]]
B = [[1.0], [1.0]]
C = [[1.0, 0.0]]
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[1e-3]]
[leader]
x0 = [0.0, 0.0]
[[followers]]
x0 = [1.0, 1.0]
gain = [[0.5, 0.5]]
[topology]
edges = [[0, 1]]
"""
    res = check_theorem1(parse_scenario(text))
    assert not res.schur
    assert res.K is None
    assert any("no steady-state Kalman gain" in f for f in res.failures)


def test_printed_example_failure_names_the_excess(scenario_dir):
    from testudo.model.scenario import load_scenario

    res = check_theorem1(load_scenario(scenario_dir / "paper-example-1.toml"))
    assert not res.schur
    assert res.rho_closed_loop > 1.2
    (msg,) = res.failures
    assert msg.startswith(f"rho(A_x) = {res.rho_closed_loop:.4g} >= 1")
    assert f"excess {res.rho_closed_loop - 1:.3g}" in msg
    np.testing.assert_allclose(res.abs_eig_A, [math.sqrt(1.25)] * 2, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# The effective attack rate: Markov chain on the run length.


@pytest.mark.parametrize(
    ("alpha", "d"), [(0.6, 2), (0.3, 4), (0.9, 1), (0.5, 3), (1.0, 2), (0.25, 0)]
)
def test_effective_rate_closed_form(alpha, d):
    # Geometric sum: alpha (1 - alpha^d) / (1 - alpha^(d+1)); at alpha = 1 every d of d+1 steps.
    want = d / (d + 1) if alpha == 1.0 else alpha * (1 - alpha**d) / (1 - alpha ** (d + 1))
    assert effective_attack_rate(alpha, d) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize(("alpha", "d"), [(0.6, 2), (0.3, 4), (0.8, 1)])
def test_effective_rate_matches_long_attack_simulation(alpha, d):
    text = f"""
[run]
seed = 7
[dynamics]
A = [[1.0]]
B = [[1.0]]
C = [[1.0]]
Q = [[1e-3]]
R = [[1e-3]]
[leader]
x0 = [0.0]
[[followers]]
x0 = [0.0]
gain = [[0.5]]
[[followers]]
x0 = [0.0]
gain = [[0.5]]
[[followers]]
x0 = [0.0]
gain = [[0.5]]
[topology]
edges = [[0, 1], [1, 2], [2, 3]]
[attack]
probability = {alpha}
max_burst = {d}
"""
    model = AttackModel(parse_scenario(text))
    steps = 40_000
    hits = np.zeros((steps, 3), dtype=bool)
    for k in range(steps):
        for r in model.decide(k).attacked:
            hits[k, r - 1] = True
    rate = hits.mean()
    # Runs are short (<= d), so the batch-of-1000 means are close to independent.
    se = hits.reshape(-1, 1000, 3).mean(axis=1).std() / math.sqrt(steps * 3 / 1000)
    assert abs(rate - effective_attack_rate(alpha, d)) < 4 * se + 1e-3
    assert rate < alpha  # the burst bound lowers the rate below the nominal alpha
    for col in hits.T:  # the burst bound: never more than d attacked steps in a row
        longest = run = 0
        for h in col:
            run = run + 1 if h else 0
            longest = max(longest, run)
        assert longest == d


# ---------------------------------------------------------------------------------------------
# `testudo check` on the command line.


def test_check_json_keys(scenario_dir, capsys):
    path = scenario_dir / "paper-example-1.toml"
    assert main(["check", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "B_bar",
        "C_bar",
        "rho_closed_loop",
        "rho_observer",
        "schur",
        "attack_rate_nominal",
        "attack_rate_effective",
        "failures",
    ):
        assert key in out, key
    assert out["schur"] is False
    assert out["rho_closed_loop"] > 1
    assert out["attack_rate_nominal"] == 0.6
    assert out["attack_rate_effective"] == pytest.approx(effective_attack_rate(0.6, 2))
    np.testing.assert_allclose(
        out["B_bar"],
        np.linalg.matrix_power(np.linalg.inv([[1.2, 0.25], [-0.2, 1.0]]), 2) @ [[0.0], [1.0]],
        rtol=1e-12,
    )
    assert len(out["failures"]) == 1


def test_check_text_report(scenario_dir, capsys):
    assert main(["check", str(scenario_dir / "paper-example-1.toml")]) == 0
    out = capsys.readouterr().out
    assert "NOT Schur" in out
    assert "0.4898" in out  # effective rate for alpha 0.6, d 2


def test_check_bad_file_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[dynamics]\nA = [[1.0, 2.0]]\n", encoding="utf-8")
    assert main(["check", str(bad), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("testudo: error: ") and str(bad) in err


def test_check_missing_file_exit_2(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err
    assert "no such scenario file" in err and len(err.strip().splitlines()) == 1


def test_attacked_growth_without_attack_is_the_closed_loop_radius(scenario_dir):
    import dataclasses

    from testudo.agents.theory import attacked_growth
    from testudo.model.scenario import NO_ATTACK, load_scenario

    for name in ("paper-example-1", "paper-example-1-designed"):
        sc = load_scenario(scenario_dir / f"{name}.toml")
        rho = check_theorem1(sc).rho_closed_loop
        # No attack: the RMS error of e(k+1) = A_x e(k) grows by rho(A_x) per step, in the limit.
        quiet = attacked_growth(dataclasses.replace(sc, attack=NO_ATTACK))
        assert quiet == pytest.approx(rho, rel=5e-3)
        if name.endswith("designed"):
            # The example's attack (alpha 0.6, d 2) makes the designed loop grow, rho < 1 or not.
            assert rho < 1 < attacked_growth(sc)


def test_check_json_reports_attacked_growth(scenario_dir, capsys):
    assert main(["check", str(scenario_dir / "paper-example-1-designed.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["schur"] is True
    assert out["attack_ms_growth"] > 1
