"""The worst attacker under [[attack.budget]] as well as the burst bound (agents/worst_budget.py)
against brute force: every periodic schedule whose repetition keeps every window's attacked
steps and onsets within the budget, checked window by window, not by the automaton's
recursion; and the finite-horizon worst against every schedule of length T enumerated."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import witness_rate

import testudo
from testudo.agents import closure_mjls
from testudo.agents import worst_floor as worst_floor_module
from testudo.agents.exact_floor import attack_units, closure_system
from testudo.agents.theory import steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.agents.worst_budget import MAX_UNIT_STATES, unit_automaton
from testudo.agents.worst_case import WorstCaseError, support_scenario, worst_case
from testudo.agents.worst_floor import worst_floor
from testudo.frontend.cli import main

BROKEN = (0.6, 1.0, 0.5)  # with a = 1.2: the unbudgeted worst attacker breaks the loop
EPS = 1e-9


def small(d: int, budget: dict | None, *, comp: str = "predict", a: float = 1.2,
          targets=None) -> testudo.Scenario:  # fmt: skip
    """Two scalar followers, 0 -> 1 -> 2 and 2 -> 1, bursts of at most d, one budget."""
    attack = {"probability": 0.5, "max_burst": d}
    if budget is not None:
        attack["budget"] = [budget]
    return testudo.Scenario.from_arrays(
        A=[[a]], B=[[1.0]], C=[[1.0]], Q=[[1e-3]], R=[[1e-3]], leader_x0=[0.0],
        follower_x0=[[1.0], [2.0]], gains=[[[g]] for g in BROKEN[:2]],
        edges=[[0, 1], [1, 2], [2, 1]], attack=attack, protocol={"compensation": comp},
    )  # fmt: skip


def within(bits: tuple[int, ...], d: int, b: dict | None) -> bool:
    """The periodic sequence, repeated for ever both ways, keeps bursts <= d and, in every
    window [s, t), attacked <= kappa + (t - s)/T and onsets <= eta + (t - s)/tau_D: windows of
    up to three periods and the rates (a longer window adds whole periods)."""
    p = len(bits)
    if all(bits) and p and d < 10**6:
        return False
    seq = bits * 4
    r = best = 0
    for x in seq:
        r = r + 1 if x else 0
        best = max(best, r)
    if best > d:
        return False
    if b is None:
        return True
    onsets = [int(seq[k] and not seq[k - 1]) for k in range(len(seq))]  # seq[-1]: wraps
    eta, tau = b.get("eta", np.inf), b.get("tau_D", np.inf)
    if sum(bits) > p / b["T"] + EPS:
        return False
    if eta < np.inf and sum(onsets[p : 2 * p]) > p / tau + EPS:
        return False
    for s in range(p, 2 * p):
        for t in range(s, s + 2 * p + 1):
            if sum(seq[s:t]) > b["kappa"] + (t - s) / b["T"] + EPS:
                return False
            if sum(onsets[s:t]) > eta + (t - s) / tau + EPS:
                return False
    return True


def loop(sc: testudo.Scenario) -> tuple[np.ndarray, list]:
    """The whole loop's jump matrices over the burst chains' joint run lengths."""
    sup = support_scenario(sc)
    dyn = sup.dynamics
    K, _ = steady_state_kalman(np.array(dyn.A), DelayFreeTransform(dyn).C_bar,
                               np.array(dyn.Q), np.array(dyn.R))  # fmt: skip
    return closure_system(sup, (1, 2), K).M, attack_units(sup)


def runs_of(bits: tuple[int, ...], periods: int) -> list[int]:
    r, out = 0, []
    for x in bits * periods:
        r = r + 1 if x else 0
        out.append(r)
    return out


def brute_force(sc: testudo.Scenario, L: int, budget: dict | None) -> float:
    """max rho(product)^(1/p) over every pair of admissible periodic sequences, p <= L."""
    M, units = loop(sc)
    d = sc.attack.max_burst
    best = 0.0
    for p in range(1, L + 1):
        per = [bits for bits in itertools.product((0, 1), repeat=p) if within(bits, d, budget)]
        for combo in itertools.product(per, repeat=len(units)):
            runs = [runs_of(bits, 2)[p:] for bits in combo]
            prod = np.eye(M.shape[1])
            for t in range(p):
                prod = M[np.ravel_multi_index([r[t] for r in runs], [d + 1] * len(units))] @ prod
            best = max(best, float(np.abs(np.linalg.eigvals(prod)).max() ** (1 / p)))
    return best


CASES = [  # d, budget, compensation, L
    (2, {"kappa": 1.0, "T": 3.0}, "predict", 8),
    (3, {"kappa": 2.0, "T": 2.0}, "hold", 7),
    (2, {"kappa": 1.0, "T": 1.5, "eta": 1.0, "tau_D": 4.0}, "predict", 8),
    (1, {"kappa": 0.0, "T": 4.0}, "none", 8),
]


@pytest.mark.parametrize(("d", "budget", "comp", "L"), CASES)
def test_bounds_against_every_schedule_within_the_budget(d, budget, comp, L):
    sc = small(d, budget, comp=comp, a=1.2 if comp != "none" else 0.9)
    wc = worst_case(sc, cycle_length=L)
    best = brute_force(sc, L, budget)
    assert wc.cycle_length_max == L
    assert wc.rho_low == pytest.approx(best, rel=1e-9)
    assert wc.rho_up >= wc.rho_low * (1 - 1e-12)
    free = worst_case(small(d, None, comp=comp, a=1.2 if comp != "none" else 0.9),
                      cycle_length=L)  # fmt: skip
    assert wc.rho_low <= free.rho_low * (1 + 1e-12)  # a budget only takes schedules away
    w = wc.witness
    for _, steps in w.attacked:  # the witness keeps the budget, window by window
        assert within(tuple(int(t in steps) for t in range(w.period)), d, budget)


def test_a_budget_that_never_binds_changes_nothing():
    """T <= 1 refills a whole step a step: the budget allows every burst of at most d."""
    plain, loose = small(2, None), small(2, {"kappa": 0.0, "T": 1.0})
    a, b = worst_case(plain, cycle_length=8), worst_case(loose, cycle_length=8)
    assert b.rho_low == pytest.approx(a.rho_low, rel=1e-12)
    assert b.witness == a.witness


@pytest.mark.parametrize(
    ("d", "kappa", "T", "longest"),
    [(5, 1.0, 4.0, 1), (5, 2.0, 4.0, 2), (2, 9.0, 4.0, 2), (5, 3.0, 2.0, 5)],
)
def test_the_longest_burst_is_the_budget_closed_form(d, kappa, T, longest):
    """From a full budget a burst of n needs n (1 - 1/T) <= kappa: n <= kappa / (1 - 1/T),
    and at most d."""
    got = unit_automaton(d, small(d, {"kappa": kappa, "T": T}).attack.budget)
    assert int(got.run.max()) == longest == min(d, int(kappa / (1 - 1 / T) + 1e-12))
    assert got.G[0].sum() == 2  # from the start: rest or attack


def test_a_decimal_period_keeps_its_lattice_of_the_written_fraction():
    """T = 3.7 is 37/10: D on multiples of 1/37 in [0, kappa], at most 37 kappa + 1 values
    per burst counter (its nearest binary fraction would give a lattice of far more)."""
    d, kappa = 3, 3.0
    got = unit_automaton(d, small(d, {"kappa": kappa, "T": 3.7}).attack.budget)
    assert len(got.hit) <= (d + 1) * (37 * kappa + 1)
    assert int(got.run.max()) == min(d, int(kappa / (1 - 1 / 3.7)))


def test_a_budget_on_a_fine_lattice_is_refused_with_its_size():
    wide = small(3, {"kappa": 50.0, "T": 1.7})  # D climbs to kappa on a fine lattice
    with pytest.raises(ValueError, match=rf"more than {MAX_UNIT_STATES} states of one unit"):
        unit_automaton(3, wide.attack.budget)
    with pytest.raises(
        WorstCaseError, match=rf"^too large for the worst case: more than {MAX_UNIT_STATES}"
    ):
        worst_case(wide)


def test_a_budget_of_another_scope_or_with_a_stop_is_refused_in_one_line():
    sc = small(2, {"kappa": 1.0, "T": 3.0, "stop": 50})
    with pytest.raises(WorstCaseError, match=r"has start/stop: the worst case takes budgets"):
        worst_case(sc)
    links = small(2, {"kappa": 1.0, "T": 3.0, "scope": "link", "links": [[1, 2]]})
    with pytest.raises(WorstCaseError, match=r"scope 'link' and the burst bound scope 'recei"):
        worst_case(links)


@pytest.mark.parametrize(("d", "budget", "T"), [(2, {"kappa": 1.0, "T": 3.0}, 8),
                                                 (2, {"kappa": 1.0, "T": 1.5, "eta": 1.0,
                                                      "tau_D": 4.0}, 8)])  # fmt: skip
def test_the_finite_horizon_worst_equals_every_budgeted_schedule(d, budget, T):
    sc = small(d, budget)
    got = worst_floor(sc, T, beam=10**6)
    assert got.method == "exact"
    sup = support_scenario(sc)
    fam = closure_mjls.ClosureFamily.of(sup, (1, 2))
    _, _, layout, s = closure_mjls.closure_layout(sup, (1, 2))
    x0 = closure_mjls.initial_state(sup, layout, s)
    e = np.concatenate([np.arange(s)[sl] for sl in fam.e_index.values()])
    systems = [fam.at(K) for K in worst_floor_module.gains(sup, T)]
    per = [bits for bits in itertools.product((0, 1), repeat=T) if _prefix_ok(bits, d, budget)]
    best = 0.0
    for combo in itertools.product(per, repeat=2):
        runs = [runs_of(bits, 1) for bits in combo]
        S, q = np.outer(x0, x0), x0
        for k, step in enumerate(systems):
            m = np.ravel_multi_index([r[k] for r in runs], [d + 1] * 2)
            M, c, W = step.M[m], step.c[m], step.W[m]
            Mq = M @ q
            S = M @ S @ M.T + np.outer(Mq, c) + np.outer(c, Mq) + np.outer(c, c) + W
            q = Mq + c
        best = max(best, float(np.trace(S[np.ix_(e, e)])) / 2)
    assert got.ms_error == pytest.approx(best, rel=1e-10)
    for _, steps in got.schedule:
        assert _prefix_ok(tuple(int(t in steps) for t in range(T)), d, budget)


def _prefix_ok(bits: tuple[int, ...], d: int, b: dict) -> bool:
    """A schedule of steps 0..T-1 from rest: bursts <= d and every window within it keeps
    the budget (the first step's attack is an onset)."""
    r = 0
    for x in bits:
        r = r + 1 if x else 0
        if r > d:
            return False
    onsets = [int(bits[k] and (k == 0 or not bits[k - 1])) for k in range(len(bits))]
    eta, tau = b.get("eta", np.inf), b.get("tau_D", np.inf)
    for s in range(len(bits)):
        for t in range(s + 1, len(bits) + 1):
            if sum(bits[s:t]) > b["kappa"] + (t - s) / b["T"] + EPS:
                return False
            if sum(onsets[s:t]) > eta + (t - s) / tau + EPS:
                return False
    return True


def test_the_budgeted_witness_is_written_without_the_budget_and_grows_at_rho_low(tmp_path):
    sc = small(2, {"kappa": 1.0, "T": 3.0})
    path, out = tmp_path / "budgeted.toml", tmp_path / "witness.toml"
    path.write_text(sc.to_toml())
    assert main(["check", "--worst-case", "--write-attack", str(out), str(path)]) == 0
    wc = worst_case(sc)
    assert wc.budgets == ("budget[0]",) and "and within budget[0]" in wc.verdict
    written = testudo.load_scenario(out)
    assert written.attack.budget == () and written.attack.probability == 0
    assert witness_rate(written, wc.witness.period) == pytest.approx(wc.rho_low, rel=0.01)
