"""The worst attacker under a duration and frequency budget as well as the burst bound.

A unit's admissible attacks are the walks of an automaton. The burst bound alone is the run
length r = 0..d of agents/chains.py (attacked iff r > 0, r = d forces a delivered step). Each
[[attack.budget]] that reaches the unit adds its discrete De Persis-Tesi state, exactly as the
budget model keeps it (agents/attack_models.BudgetAttack):

    D(k+1) = max(0, D(k) + a(k) - 1/T),        an attack needs D(k) + 1 - 1/T <= kappa,
    E(k+1) = max(0, E(k) + o(k) - 1/tau_D),    an onset needs  E(k) + 1 - 1/tau_D <= eta,

a(k) the attack of step k and o(k) = a(k) and not a(k-1). So every window [s, t) keeps its
attacked steps <= kappa + (t - s)/T and its onsets <= eta + (t - s)/tau_D. D stays in
[0, kappa] and E in [0, eta], on the lattice of sums of 1 and -1/T (T as written: 3.7 puts D
on multiples of 1/37): for T = p/q about p kappa values per burst counter, few where T
(tau_D) is a ratio of small integers, many where p kappa (p eta) is large. The automaton is
the reachable part from (0, 0, 0); beyond MAX_UNIT_STATES states of one unit it is refused
with its size.

The attacker here keeps to the bound d and to every budget at once; the budget model's own
strategy (greedy or random) plays no part. The loop's jump matrix depends on the unit's
attack only, so a node of the product automaton takes the matrix of its run lengths:
:func:`refine` re-indexes a block of agents/worst_case.py by :func:`product`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from fractions import Fraction

import numpy as np

from testudo.model.attack_config import BudgetDoS
from testudo.model.scenario import Scenario

MAX_UNIT_STATES = 1024  # states of one unit's automaton (run length x budget states)
BUDGET_EPS = 1e-9  # as the budget model: rounding never costs an allowed step


@dataclasses.dataclass(frozen=True, eq=False)
class UnitAutomaton:
    """One unit's admissible attacks.

    Attributes:
        G: [state, state] bool, G[u, v]: v may follow u.
        hit: [state] bool, the step that enters the state is attacked.
        run: [state] int, its run length r (the burst chain's state, 0..d).
    """

    G: np.ndarray
    hit: np.ndarray
    run: np.ndarray

    @classmethod
    def bursts(cls, d: int) -> UnitAutomaton:
        """The burst bound alone: r -> r + 1 while r < d, and r -> 0."""
        G = np.zeros((d + 1, d + 1), dtype=bool)
        G[:, 0] = True
        for r in range(d):
            G[r, r + 1] = True
        return cls(G, np.arange(d + 1) > 0, np.arange(d + 1))


def unit_automaton(d: int, budgets: Sequence[BudgetDoS]) -> UnitAutomaton:
    """The reachable automaton of one unit under the burst bound d and `budgets` (module
    docstring), state 0 the start (no attack yet, every budget full).

    Raises:
        ValueError: beyond MAX_UNIT_STATES states (the message names the count).
    """
    if not budgets:
        return UnitAutomaton.bursts(d)
    start = (0, *([Fraction(0)] * (2 * len(budgets))))
    index = {start: 0}
    order = [start]
    edges: list[tuple[int, int]] = []
    k = 0
    while k < len(order):
        state = order[k]
        for a in (False, True):
            nxt = _next(state, a, d, budgets)
            if nxt is None:
                continue
            if nxt not in index:
                if len(order) >= MAX_UNIT_STATES:
                    raise ValueError(
                        f"more than {MAX_UNIT_STATES} states of one unit's automaton "
                        f"(bursts of at most {d} and {len(budgets)} budget(s))"
                    )
                index[nxt] = len(order)
                order.append(nxt)
            edges.append((k, index[nxt]))
        k += 1
    G = np.zeros((len(order), len(order)), dtype=bool)
    for u, v in edges:
        G[u, v] = True
    run = np.array([s[0] for s in order], dtype=np.int64)
    return UnitAutomaton(G, run > 0, run)


def _next(state: tuple, a: bool, d: int, budgets: Sequence[BudgetDoS]) -> tuple | None:
    """The state after a step with attack `a`, None where the bound or a budget forbids it.
    D and E are exact fractions (of T and tau_D as written), so the lattice does not drift;
    the tests against kappa and eta allow BUDGET_EPS, as the budget model does."""
    r = state[0]
    if a and r >= d:
        return None
    out: list = [r + 1 if a else 0]
    for b, cfg in enumerate(budgets):
        D, E = state[1 + 2 * b], state[2 + 2 * b]
        drain, refill = _per_step(cfg.T), _per_step(cfg.tau_D)
        onset = a and r == 0
        if a and float(D + 1 - drain) > cfg.kappa + BUDGET_EPS:
            return None
        if onset and float(E + 1 - refill) > cfg.eta + BUDGET_EPS:
            return None
        D = max(Fraction(0), D + int(a) - drain)
        E = Fraction(0) if math.isinf(cfg.eta) else max(Fraction(0), E + int(onset) - refill)
        out += [D, E]
    return tuple(out)


def _per_step(period: float) -> Fraction:
    """1/period as an exact fraction of the period as written (its shortest decimal: 3.7 is
    37/10, not the binary fraction nearest it), 0 for an infinite period."""
    return Fraction(0) if math.isinf(period) else 1 / Fraction(repr(float(period)))


def budget_refusal(scenario: Scenario) -> str | None:
    """Why the scenario's budgets cannot join the worst case (None: they can, or none)."""
    att = scenario.attack
    for b in att.budget:
        if b.reach.scope != att.scope:
            return (f"[[attack.budget]] {b.name!r} has scope {b.reach.scope!r} and the burst "
                    f"bound scope {att.scope!r}: the worst case needs one scope")  # fmt: skip
        if b.reach.start or b.reach.stop is not None:
            return (f"[[attack.budget]] {b.name!r} has start/stop: the worst case takes "
                    "budgets that hold at every step")  # fmt: skip
    return None


def within(scenario: Scenario) -> str:
    """The budgets the worst attacker keeps besides d, for the verdict: " and within
    budget[0], b2" or ""."""
    names = [b.name for b in scenario.attack.budget]
    return " and within " + ", ".join(names) if names else ""


def unit_budgets(scenario: Scenario, label: tuple[int, ...]) -> tuple[BudgetDoS, ...]:
    """The budgets that reach a unit, labelled (receiver,) or (sender, receiver)."""
    unit = label[0] if len(label) == 1 else label
    return tuple(b for b in scenario.attack.budget if unit in b.reach.units)


def automata(scenario: Scenario, labels: Sequence[tuple[int, ...]]) -> list[UnitAutomaton]:
    """Per unit label, its automaton under d and the budgets that reach it.

    Raises:
        ValueError: a unit's automaton is too large (agents/worst_case.py words it).
    """
    d = scenario.attack.max_burst
    return [unit_automaton(d, unit_budgets(scenario, lab)) for lab in labels]


def product(autos: Sequence[UnitAutomaton], d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joint automaton of independent units, in kron order: (G, hit [node, unit], the
    node's index in the burst chains' joint state, run lengths with sizes d + 1 each)."""
    G = np.ones((1, 1), dtype=bool)
    hit = np.zeros((1, 0), dtype=bool)
    base = np.zeros(1, dtype=np.int64)
    for a in autos:
        n = len(a.hit)
        G = np.kron(G, a.G).astype(bool)
        hit = np.concatenate([np.repeat(hit, n, axis=0), np.tile(a.hit, len(hit))[:, None]],
                             axis=1)  # fmt: skip
        base = (np.repeat(base, n) * (d + 1) + np.tile(a.run, len(base))).astype(np.int64)
    return G, hit, base


def refine(
    scenario: Scenario, M: np.ndarray, labels: Sequence[tuple[int, ...]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A block's matrices over the budgeted product automaton: (M [node, k, k], G, hit), or
    None where no budget reaches its units (the burst chains' block is already exact).

    Args:
        scenario: the scenario (its max_burst and budgets).
        M: [joint run lengths, k, k] the block's matrices in kron order of `labels`.
        labels: the block's units.

    Raises:
        ValueError: a unit's automaton is too large.
    """
    if not any(unit_budgets(scenario, lab) for lab in labels):
        return None
    G, hit, base = product(automata(scenario, labels), scenario.attack.max_burst)
    return np.ascontiguousarray(M[base]), G, hit
