"""The worst mean-square error at a finite horizon T, noise included, over admissible schedules.

For one schedule theta(0..T-1) (a walk of agents/worst_case.py's automaton, from every counter
at 0) the attacked loop of agents/exact_floor.py is a linear system with noise, and its
moments follow exactly (Costa, Fragoso & Marques, ch. 3 with one mode a step):

    q(k+1) = M q + c,    S(k+1) = M S M^T + M q c^T + c q^T M^T + c c^T + W,

M, c, W those of theta(k) at the filter's gain K(k) (from P0, as the exact floor's
transient). The worst schedule maximises E||z_i - z_0 - f_i||^2 at T averaged over the
followers. The program keeps, per node of the automaton and step, the candidates (S, q) of
the walks that end there: all of them while they are at most `beam` a node (then the result
is exact: every schedule), else the `beam` largest by the error at that step (a beam: a lower
bound on the worst, said in `method`). Closures that share neither followers nor attack units
are independent, and their worsts add up.
"""

from __future__ import annotations

import numpy as np

from testudo.agents import worst_budget
from testudo.agents.closure_mjls import (
    ClosureFamily,
    attack_units,
    closure_layout,
    closures,
    initial_state,
)
from testudo.agents.exact_floor import not_exact, transient
from testudo.agents.transform import DelayFreeTransform
from testudo.agents.worst_case import WorstCaseError, WorstFloor, refusal, support_scenario
from testudo.model.scenario import Scenario

BEAM = 16  # candidates kept per automaton node and step
FLOOR_HORIZON = 60  # check --worst-case: T = min(run.steps, this)
MAX_NODES = 1024  # joint counters of one group of closures
MAX_ENTRIES = 4_000_000  # nodes x beam x states^2: the candidates' second moments, at most


def _groups(scenario: Scenario, units: list) -> list[tuple[tuple[int, ...], list]]:
    """Closures joined where they share a follower or an attack unit: (followers, units)."""
    groups: list[tuple[set, set]] = []
    for c in closures(scenario):
        edges = {(i, j) for i in c for j, _ in scenario.in_neighbours(i)}
        mine = {k for k, u in enumerate(units) if set(u.edges) & edges}
        fs = set(c)
        for g in [g for g in groups if g[0] & fs or g[1] & mine]:
            groups.remove(g)
            fs, mine = fs | g[0], mine | g[1]
        groups.append((fs, mine))
    return [(tuple(sorted(fs)), [units[k] for k in sorted(mine)]) for fs, mine in groups]


def gains(scenario: Scenario, horizon: int) -> list[np.ndarray]:
    """K(k), k = 0..horizon-1: the filter's gain from P0 (zero before h2: no measurement)."""
    dyn = scenario.dynamics
    A, Q, R = np.array(dyn.A), np.array(dyn.Q), np.array(dyn.R)
    Cb = DelayFreeTransform(dyn).C_bar
    P, out = np.array(dyn.P0, dtype=float), []
    for k in range(horizon):
        if k >= dyn.h2:
            K = P @ Cb.T @ np.linalg.inv(Cb @ P @ Cb.T + R)
            I_KH = np.eye(dyn.n) - K @ Cb
            P = I_KH @ P @ I_KH.T + K @ R @ K.T
        else:
            K = np.zeros((dyn.n, dyn.l))
        out.append(K)
        P = A @ P @ A.T + Q
    return out


def worst_floor(scenario: Scenario, horizon: int, *, beam: int = BEAM) -> WorstFloor:
    """The worst mean-square consensus error at step `horizon` (module docstring).

    Raises:
        WorstCaseError: where the worst case is not covered, or a group is too large.
    """
    why = refusal(scenario)
    if why is not None:
        raise WorstCaseError(why)
    sup = support_scenario(scenario)
    Ks = gains(sup, horizon)
    total, exact, schedule = 0.0, True, []
    for followers, units in _groups(sup, attack_units(sup)):
        value, full, rows = _group_worst(sup, followers, units, Ks, beam)
        total += value
        exact &= full
        schedule += rows
    random = None
    try:  # the random attacker's exact floor: not where a budget model attacks as well
        if not_exact(scenario) is None:
            random = float(transient(scenario, horizon + 1)[horizon])
    except (ValueError, np.linalg.LinAlgError):
        random = None
    return WorstFloor(horizon, total / sup.n_followers, "exact" if exact else f"beam {beam}",
                      tuple(sorted(schedule)), random)  # fmt: skip


def _group_worst(sc: Scenario, followers, units, Ks, beam):
    """(sum over `followers` of the worst E||e_i||^2 at T, no pruning?, its schedule)."""
    labels = [(u.edges[0][0],) if sc.attack.scope == "receiver" else (u.edges[0][1], u.edges[0][0])
              for u in units]  # fmt: skip
    try:  # the bursts' and budgets' joint automaton (agents/worst_budget.py)
        G, hit, base = worst_budget.product(worst_budget.automata(sc, labels), sc.attack.max_burst)
    except ValueError as exc:
        raise WorstCaseError(f"too large for the finite-horizon worst case: {exc}") from None
    N = len(hit)
    s = closure_layout(sc, followers)[3]
    if N > MAX_NODES or N * min(beam, 2) * s * s > MAX_ENTRIES:
        raise _too_large(N, s, beam, followers)
    fam = ClosureFamily.of(sc, followers)
    _, _, layout, s = closure_layout(sc, followers)
    x0 = initial_state(sc, layout, s)
    e = np.concatenate([np.arange(s)[sl] for sl in fam.e_index.values()])
    S, q = np.outer(x0, x0)[None], x0[None]
    at, path = np.array([0]), np.zeros((1, 0), dtype=np.int64)  # step 0 follows counters 0
    full = True
    for K in Ks:
        sys = fam.at(K)
        src, nxt = np.nonzero(G[at])
        if len(src) * s * s > MAX_ENTRIES:  # the candidates' second moments would not fit
            raise _too_large(N, s, beam, followers)
        M, c, W = sys.M[base[nxt]], sys.c[base[nxt]], sys.W[base[nxt]]
        Mq = np.einsum("aij,aj->ai", M, q[src])
        cross = Mq[:, :, None] * c[:, None, :]
        S = M @ S[src] @ np.transpose(M, (0, 2, 1)) + cross + np.transpose(cross, (0, 2, 1))
        S += c[:, :, None] * c[:, None, :] + W
        q, at = Mq + c, nxt
        path = np.concatenate([path[src], nxt[:, None]], axis=1)
        score = np.trace(S[:, e][:, :, e], axis1=1, axis2=2)
        keep = np.zeros(len(at), dtype=bool)
        for v in np.unique(at):
            mine = np.flatnonzero(at == v)
            if len(mine) > beam:
                full = False
                mine = mine[np.argsort(score[mine])[-beam:]]
            keep[mine] = True
        S, q, at, path = S[keep], q[keep], at[keep], path[keep]
    score = np.trace(S[:, e][:, :, e], axis1=1, axis2=2)
    best = int(np.argmax(score))
    rows = []
    for k, lab in enumerate(labels):
        steps = tuple(int(t) for t, v in enumerate(path[best]) if hit[v, k])
        if steps:
            rows.append((lab, steps))
    return float(score[best]), full, rows


def _too_large(N: int, s: int, beam: int, followers) -> WorstCaseError:
    return WorstCaseError(
        f"too large for the finite-horizon worst case: {N} modes x {s} states x beam {beam} "
        f"(limits {MAX_NODES} modes, {MAX_ENTRIES} entries) in followers {list(followers)}"
    )
