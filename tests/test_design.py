"""The common-gain design (agents/design.py), `testudo design` and `--write`."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from testudo.agents.design import design_common_gain, mahler_measure, radius_bound, spread_bound
from testudo.agents.theory import check_theorem1
from testudo.frontend.cli import main
from testudo.model.scenario import load_scenario, parse_scenario


def _fmt(M) -> str:
    M = np.atleast_2d(np.asarray(M, dtype=float))
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in M) + "]"


def _scenario_text(A, B, edges, *, h1=1, h2=1, gain=None) -> str:
    n, m = np.shape(B)
    gain = np.full((m, n), 0.1) if gain is None else gain
    N = max(e[1] for e in edges)
    lines = [
        "# a generated test scenario",
        "[dynamics]",
        f"A = {_fmt(A)}",
        f"B = {_fmt(B)}",
        f"C = {_fmt(np.eye(n)[:1])}",
        f"input_delay = {h1}",
        f"output_delay = {h2}",
        f"Q = {_fmt(1e-3 * np.eye(n))}",
        "R = [[1e-3]]",
        "[leader]",
        f"x0 = {[0.0] * n}",
        f"input = {[0.0] * m}",
    ]
    for _ in range(N):
        lines += ["[[followers]]", f"x0 = {[1.0] * n}", f"gain = {_fmt(gain)}"]
    lines += ["[topology]", f"edges = {edges}"]
    return "\n".join(lines) + "\n"


def _kron_rho(sc, G) -> float:
    """rho(A_x) for a common gain, independently: I (x) A - (L + diag b) (x) B_bar G."""
    A = np.array(sc.dynamics.A)
    B_bar = np.linalg.solve(np.linalg.matrix_power(A, sc.dynamics.h1), sc.dynamics.B)
    N = sc.n_followers
    H = np.zeros((N, N))
    for e in sc.edges:
        H[e.receiver - 1, e.receiver - 1] += e.weight
        if e.sender > 0:
            H[e.receiver - 1, e.sender - 1] -= e.weight
    return float(max(abs(np.linalg.eigvals(np.kron(np.eye(N), A) - np.kron(H, B_bar @ G)))))


def _random_case(rng, *, m: int):
    """A rotation-and-scale A (mildly unstable) and an undirected follower graph (real spectrum)."""
    n = 2
    th = rng.uniform(0.1, 1.0)
    r1, r2 = rng.uniform(0.8, 1.3, size=2)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    T = rng.normal(size=(2, 2)) + 2 * np.eye(2)
    A = T @ (np.diag([r1, r2]) @ R) @ np.linalg.inv(T)
    B = rng.normal(size=(n, m))
    N = int(rng.integers(2, 6))
    edges = [[0, 1]]
    for i in range(2, N + 1):  # a random tree among followers, both directions
        j = int(rng.integers(1, i))
        edges += [[j, i], [i, j]]
    if rng.random() < 0.5 and N > 2:
        edges.append([0, N])
    return A, B, edges


def test_paper_examples_designed_gains_are_schur(scenario_dir):
    for name in ("paper-example-1", "paper-example-2"):
        sc = load_scenario(scenario_dir / f"{name}.toml")
        d = design_common_gain(sc)
        assert d.consensusable, d.reason
        assert len(d.gains) == sc.n_followers
        assert all(np.array_equal(G, d.gains[0]) for G in d.gains)
        assert d.gains[0].shape == (sc.dynamics.m, sc.dynamics.n)
        rho = _kron_rho(sc, d.gains[0])
        assert d.rho_closed_loop == pytest.approx(rho, rel=1e-9)
        assert rho < 1
        # Barely consensusable: prod|mu| = det A = 1.25 against a spread bound of 3/sqrt(5).
        assert d.mahler_measure == pytest.approx(1.25, rel=1e-12)
        assert d.spread_bound == pytest.approx(3 / math.sqrt(5), rel=1e-9)
        assert d.radius_bound == pytest.approx(math.sqrt(1.25 * math.sqrt(5) / 3), rel=1e-9)
        assert d.radius_bound <= rho < d.radius_bound + 0.01


@pytest.mark.parametrize("seed", range(16))
def test_random_single_input_design_agrees_with_you_xie(seed):
    rng = np.random.default_rng(seed)
    A, B, edges = _random_case(rng, m=1)
    sc = parse_scenario(_scenario_text(A, B, edges, h1=int(rng.integers(0, 3))))
    d = design_common_gain(sc)
    lams = np.linalg.eigvals(np.diag(sc.adjacency.sum(1) + sc.leader_weights) - sc.adjacency)
    spread = (lams.real.max() + lams.real.min()) / (lams.real.max() - lams.real.min())
    mahler = float(np.prod([abs(z) for z in np.linalg.eigvals(A) if abs(z) >= 1]))
    assert d.spread_bound == pytest.approx(spread, rel=1e-9)
    assert d.mahler_measure == pytest.approx(mahler, rel=1e-9)
    if mahler < 0.97 * spread:
        assert d.consensusable, d.reason
        assert _kron_rho(sc, d.gains[0]) == pytest.approx(d.rho_closed_loop, rel=1e-9)
        assert d.rho_closed_loop < 1
    elif mahler > spread:
        assert not d.consensusable
        assert "not consensusable" in d.reason
    # No gain beats the bound, and the design gets near it.
    assert d.rho_closed_loop >= d.radius_bound - 1e-9
    assert d.rho_closed_loop < d.radius_bound + 0.01


@pytest.mark.parametrize("seed", range(5))
def test_random_multi_input_design_is_schur(seed):
    rng = np.random.default_rng(50 + seed)
    A, B, edges = _random_case(rng, m=2)
    sc = parse_scenario(_scenario_text(A, B, edges, h1=int(rng.integers(0, 3))))
    d = design_common_gain(sc)
    # Two independent inputs: each unstable mode can be handled by its own input direction.
    assert d.consensusable, d.reason
    assert _kron_rho(sc, d.gains[0]) == pytest.approx(d.rho_closed_loop, rel=1e-9)
    assert d.rho_closed_loop < 1


def _not_consensusable_text() -> str:
    # Scalar a = 2; L + diag(b) has eigenvalues (3 +- sqrt 5)/2, spread bound 3/sqrt 5 < 2.
    return _scenario_text([[2.0]], [[1.0]], [[0, 1], [1, 2], [2, 1]], h1=0, h2=0)


def test_non_consensusable_case_is_reported():
    sc = parse_scenario(_not_consensusable_text())
    d = design_common_gain(sc)
    assert not d.consensusable
    assert d.reason.startswith("no common gain found")
    assert "not consensusable" in d.reason
    # Closed form for a scalar: min_c max_j |a - c l_j| = a (l_max - l_min) / (l_max + l_min).
    lo, hi = (3 - math.sqrt(5)) / 2, (3 + math.sqrt(5)) / 2
    best = 2 * (hi - lo) / (hi + lo)
    assert d.radius_bound == pytest.approx(best, rel=1e-9)
    grid = np.linspace(0.01, 10, 20001)
    assert min(max(abs(2 - c * lo), abs(2 - c * hi)) for c in grid) == pytest.approx(best, abs=1e-3)
    assert d.rho_closed_loop == pytest.approx(best, abs=1e-4)


def test_bounds_closed_forms():
    A = np.diag([2.0, 0.5, -1.5])
    assert mahler_measure(A) == pytest.approx(3.0)
    assert mahler_measure(A, 0.25) == pytest.approx(8 * 2 * 6)
    assert spread_bound(np.array([1.0, 3.0])) == pytest.approx(2.0)
    assert spread_bound(np.array([1 + 1j, 1 - 1j])) is None
    assert math.isinf(spread_bound(np.array([1.0, 1.0])))
    # Scalar a: the best radius is a (h - l) / (h + l).
    assert radius_bound(np.array([[3.0]]), np.array([1.0, 3.0]), 1) == pytest.approx(1.5)


# ---------------------------------------------------------------------------------------------
# `testudo design` on the command line and `--write`.


def test_design_cli_writes_a_scenario_that_passes_check(scenario_dir, tmp_path, capsys):
    src = scenario_dir / "paper-example-1.toml"
    out = tmp_path / "designed.toml"
    assert main(["design", str(src), "--json", "--write", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["consensusable"] is True
    assert len(res["gains"]) == 6 and np.shape(res["gains"][0]) == (1, 2)
    assert res["rho_closed_loop"] < 1
    designed = load_scenario(out)
    chk = check_theorem1(designed)
    assert chk.schur, chk.failures
    assert chk.rho_closed_loop == pytest.approx(res["rho_closed_loop"], abs=1e-6)
    # Only the gains, the name and the description changed; comments are kept.
    old = src.read_text().splitlines()
    new = out.read_text().splitlines()
    assert new[0].startswith("# Generated by `testudo design`")
    assert f"rho(A_x) = {chk.rho_closed_loop:.6g}" in new[1]
    body = new[len(new) - len(old) :]
    changed = [(a, b) for a, b in zip(old, body, strict=True) if a != b]
    assert len(changed) == 8  # 6 gains + name + description
    assert all(b.startswith(("gain = ", "name = ", "description = ")) for _, b in changed), changed
    a, b = tomllib.loads(src.read_text()), tomllib.loads(out.read_text())
    assert b["name"] == "designed"
    for key in ("run", "dynamics", "leader", "topology", "attack", "view"):
        assert a[key] == b[key]


def test_write_replaces_multiline_gains(tmp_path):
    text = _scenario_text([[1.1, 0.2], [0.0, 0.9]], [[0.0], [1.0]], [[0, 1], [1, 2]])
    text = text.replace("gain = [[0.1, 0.1]]", "gain = [\n  [0.1, 0.1],  # row 0\n]")
    src = tmp_path / "multi.toml"
    src.write_text(text, encoding="utf-8")
    out = tmp_path / "multi-designed.toml"
    assert main(["design", str(src), "--write", str(out)]) == 0
    designed = load_scenario(out)
    assert check_theorem1(designed).schur
    assert "# a generated test scenario" in out.read_text()
    assert "row 0" not in out.read_text()


def test_design_cli_not_consensusable_exits_1(tmp_path, capsys):
    src = tmp_path / "hopeless.toml"
    src.write_text(_not_consensusable_text(), encoding="utf-8")
    out = tmp_path / "never.toml"
    assert main(["design", str(src), "--write", str(out)]) == 1
    text = capsys.readouterr().out
    assert "no common gain found" in text and "not consensusable" in text
    assert not out.exists()
    assert main(["design", str(src), "--json"]) == 1
    res = json.loads(capsys.readouterr().out)
    assert res["consensusable"] is False and res["rho_closed_loop"] > 1


def test_design_cli_bad_file_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[dynamics]\nA = [[0.0]]\n", encoding="utf-8")
    assert main(["design", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err
