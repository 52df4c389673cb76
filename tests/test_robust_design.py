"""Attack-aware design (agents/robust_design.py): the exact mean-square growth of the attacked
loop (agents/jump_growth.py) against closed forms and independent Monte Carlo, and the shipped
robust paper scenarios settling under their own attacks where the Theorem 1 gains grow."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest

from testudo.agents import robust_design
from testudo.agents.batched import simulate_batch
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.robust_design import (
    AttackedLoop,
    design_attack_aware,
    follower_groups,
    group_growth,
    second_moment_matrix,
)
from testudo.agents.simulate import run_once
from testudo.agents.theory import attacked_growth, check_theorem1, spectral_radius
from testudo.frontend.cli import main
from testudo.model.scenario import NO_ATTACK, load_scenario, parse_scenario

PAPER_A = [[1.2, 0.25], [-0.2, 1.0]]


def _small_text(*, alpha: float = 0.6, d: int = 1, compensation: str = "predict") -> str:
    """The paper's agents, two followers in a loop 1 <-> 2, follower 1 hearing the leader."""
    return f"""# a small attacked loop
[dynamics]
A = {PAPER_A}
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
input_delay = 2
output_delay = 1
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[2e-3]]
[leader]
x0 = [1.0, 5.0]
input = [0.8]
[[followers]]
x0 = [1.5, 1.0]
gain = [[0.97531063, 1.3687105]]
[[followers]]
x0 = [2.5, 2.0]
gain = [[0.97531063, 1.3687105]]
[topology]
edges = [[0, 1], [1, 2], [2, 1]]
[attack]
probability = {alpha}
max_burst = {d}
[protocol]
compensation = "{compensation}"
"""


def _gains(sc) -> list[np.ndarray]:
    return [np.array(a.gain) for a in sc.agents[1:]]


def _quarters(ms: np.ndarray) -> tuple[float, float]:
    q = len(ms) // 4
    return float(ms[2 * q : 3 * q].mean()), float(ms[3 * q :].mean())


# ---------------------------------------------------------------------------------------------
# The exact second-moment recursion.


def test_groups_of_the_paper_topology(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    # 1 <-> 2 and 4 <-> 5 are loops; 3 and 6 only listen to them (senders first).
    assert follower_groups(sc.adjacency) == [[0, 1], [3, 4], [2], [5]]


def test_groups_give_the_growth_of_the_whole_branch(scenario_dir):
    """One jump system for the branch 1, 2, 3 (27 modes, 12 states) has the largest of the
    groups' growths: the decomposition into strongly connected groups is exact."""
    sc = load_scenario(scenario_dir / "paper-example-1-designed.toml")
    loop = AttackedLoop.of(sc)
    whole = group_growth(loop.system(_gains(sc), (0, 1, 2)))
    parts = [group_growth(loop.system(_gains(sc), g)) for g in ((0, 1), (2,))]
    assert whole == pytest.approx(max(parts), rel=1e-8)
    assert parts[1] < parts[0]


def test_without_attack_the_growth_is_rho_of_A_x_squared(scenario_dir):
    """alpha = 0: no jumps, X -> M X M^T, whose spectral radius is rho(M)^2 = rho(A_x)^2."""
    sc = load_scenario(scenario_dir / "paper-example-1-designed.toml")
    quiet = dataclasses.replace(sc, attack=dataclasses.replace(sc.attack, probability=0.0))
    loop = AttackedLoop.of(quiet)
    rho = check_theorem1(sc).rho_closed_loop
    assert loop.ms_growth(_gains(sc)) == pytest.approx(rho**2, rel=1e-9)


def test_matrix_form_equals_the_recursion():
    """(M (x) M) blocks weighted by the chain equal one step of the tensor recursion."""
    sc = parse_scenario(_small_text(d=3), "small.toml")
    loop = AttackedLoop.of(sc)
    rng = np.random.default_rng(5)
    gains = [rng.normal(size=(1, 2)) for _ in range(2)]
    sys = loop.system(gains, (0, 1))
    assert sys.M.shape == (16, 8, 8)  # runs 0..3 of two receivers; e_1, e_2, p_12, p_21
    S = rng.normal(size=(16, 8, 8))
    L = second_moment_matrix(sys)
    assert np.allclose(L @ S.ravel(), sys.step(S).ravel(), atol=1e-12)
    # The chains conserve probability: the all-ones functional is invariant under the P part.
    assert all(np.allclose(P.sum(axis=1), 1.0) for P in sys.P)
    assert group_growth(sys) == pytest.approx(spectral_radius(L), rel=1e-8)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-example-1-designed", "paper-example-2-designed"])
def test_exact_growth_agrees_with_an_independent_monte_carlo(scenario_dir, name):
    """sqrt(exact) against agents/theory.attacked_growth (seeded, 3000 paths)."""
    sc = load_scenario(scenario_dir / f"{name}.toml")
    exact = np.sqrt(AttackedLoop.of(sc).ms_growth(_gains(sc)))
    mc = attacked_growth(sc, paths=3000, steps=300, seed=3)
    assert mc == pytest.approx(exact, abs=2e-3)


def test_unsupported_modes_are_refused():
    for text, what in [
        (_small_text(compensation="hold"), "'hold'"),
        (_small_text().replace("[protocol]", 'scope = "link"\n[protocol]'), "'link'"),
    ]:
        with pytest.raises(ValueError, match=f"predict.*receiver-scope.*{what}"):
            AttackedLoop.of(parse_scenario(text, "small.toml"))


# ---------------------------------------------------------------------------------------------
# The finding on the paper's examples (pinned): Theorem 1 gains grow, the robust ones decay.


@pytest.mark.parametrize(
    ("name", "designed", "robust"),
    [("paper-example-1", 1.05163, 0.86837), ("paper-example-2", 1.02245, 0.92473)],
)
def test_robust_paper_gains_are_mean_square_stable(scenario_dir, name, designed, robust):
    des = load_scenario(scenario_dir / f"{name}-designed.toml")
    rob = load_scenario(scenario_dir / f"{name}-robust.toml")
    assert AttackedLoop.of(des).ms_growth(_gains(des)) == pytest.approx(designed, abs=1e-5)
    assert AttackedLoop.of(rob).ms_growth(_gains(rob)) == pytest.approx(robust, abs=1e-5)
    chk = check_theorem1(rob)
    assert chk.schur, chk.failures  # Theorem 1 still holds
    # Same dynamics, topology and attack as the printed file: only the gains differ.
    src = load_scenario(scenario_dir / f"{name}.toml")
    assert rob.attack == src.attack and rob.edges == src.edges
    assert np.array_equal(rob.dynamics.A, src.dynamics.A)


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_full_closed_loop_settles_under_the_attack(scenario_dir, name):
    """Batched engine, noise + observer + attacks, 200 steps: a positive, stable floor for the
    robust gains; the Theorem 1 gains on the same draws keep growing."""
    rob = load_scenario(scenario_dir / f"{name}-robust.toml")
    des = load_scenario(scenario_dir / f"{name}-designed.toml")
    q3, q4 = _quarters(simulate_batch(rob, 300, draws="fast").ms.mean(axis=0))
    assert 0.8 < q4 / q3 < 1.2
    assert 1.0 < q4 < 20.0  # a floor, not zero (and not small: see docs/robust-design.md)
    d3, d4 = _quarters(simulate_batch(des, 300, draws="fast").ms.mean(axis=0))
    assert d4 > 2 * d3 and d4 > 50 * q4
    # The attack-free floor of the robust gains is finite too.
    f3, f4 = _quarters(
        simulate_batch(dataclasses.replace(rob, attack=NO_ATTACK), 300, draws="fast").ms.mean(0)
    )
    assert 0.8 < f4 / f3 < 1.2 and f4 < 30.0


def test_reference_runs_settle_too(scenario_dir):
    """agents/simulate.run_once (filterpy observer, per-agent cores) for a few runs."""
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml")
    ms = np.mean([consensus_error(run_once(sc, run=r).z, offsets_of(sc)) for r in range(4)], 0)
    q3, q4 = _quarters(ms)
    assert q4 < 1.5 * q3 and q4 < 30.0


# ---------------------------------------------------------------------------------------------
# The optimiser and `testudo design --attacks`.


@pytest.mark.slow
def test_design_makes_an_unstable_small_loop_stable():
    sc = parse_scenario(_small_text(), "small.toml")
    loop = AttackedLoop.of(sc)
    assert loop.ms_growth(_gains(sc)) > 1  # the common Theorem 1 gain grows under the attack
    res = design_attack_aware(sc, start=_gains(sc), restarts=0, maxiter=150)
    assert res.start_ms_growth == pytest.approx(loop.ms_growth(_gains(sc)), rel=1e-9)
    assert res.stable and res.ms_growth < 0.95
    assert res.ms_growth == pytest.approx(loop.ms_growth(res.gains), rel=1e-9)
    assert res.rho_closed_loop < 1
    assert res.groups == ((1, 2),)


@pytest.mark.slow
def test_design_cli_attacks_writes_a_stable_scenario(tmp_path, capsys, monkeypatch):
    # A shorter search than the command's default keeps the test fast; the path is the same.
    fast = functools.partial(robust_design.design_attack_aware, restarts=0, maxiter=100)
    monkeypatch.setattr(robust_design, "design_attack_aware", fast)
    src = tmp_path / "small.toml"
    src.write_text(_small_text(), encoding="utf-8")
    out = tmp_path / "small-robust.toml"
    assert main(["design", str(src), "--attacks", "--json", "--write", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["stable"] is True and res["ms_growth"] < 1 < res["start_ms_growth"]
    assert res["rms_growth"] == pytest.approx(np.sqrt(res["ms_growth"]))
    written = load_scenario(out)
    assert written.name == "small-robust"
    assert AttackedLoop.of(written).ms_growth(_gains(written)) == pytest.approx(
        res["ms_growth"], rel=1e-9
    )
    assert out.read_text().startswith("# Generated by `testudo design --attacks`")


def test_design_cli_attacks_errors(tmp_path, capsys):
    quiet = tmp_path / "quiet.toml"
    quiet.write_text(_small_text(alpha=0.0), encoding="utf-8")
    assert main(["design", str(quiet), "--attacks"]) == 2
    assert "no Bernoulli attack" in capsys.readouterr().err
    hold = tmp_path / "hold.toml"
    hold.write_text(_small_text(compensation="hold"), encoding="utf-8")
    assert main(["design", str(hold), "--attacks"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'hold'" in err
