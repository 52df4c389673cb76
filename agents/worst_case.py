"""The worst attacker within the paper's burst bound: bounds on the constrained JSR of the loop.

The paper's attacker is random (Bernoulli drops, runs cut at d). Here the attacker picks its
moments: per attack unit (a receiver, or a link with scope "link", within `attack.targets`) a
burst counter r = 0..d, and a unit whose counter is at d must deliver (Chain.bernoulli's
support, whatever alpha). The loop is the noise-free attacked error loop of the exact floor,

    x(k+1) = M_theta(k) x(k),    theta(k) a walk of the automaton,

with the same states and jump matrices (agents/exact_floor.py: the predict, hold and none
compensations; the node of the automaton is the chains' joint state, and M_theta is its jump
matrix). Its growth is the constrained joint spectral radius (CJSR)

    rho = lim_k max over admissible walks of length k of ||M_theta(k-1) ... M_theta(0)||^(1/k).

The jump matrices are block triangular over the strongly connected parts of their joint
pattern (the filters' errors, each follower group with its copies, ...), so rho is the largest
of the blocks' CJSRs, each over only the units that change its block (the units' automata are
independent: the projection is exact). Per block:

- rho_low: max over closed walks of length <= L of rho(product)^(1/length), a lower bound
  (Gripenberg, "Computing the joint spectral radius", Linear Algebra Appl. 1996): a search of
  walks, each cycle from its lowest node, a prefix pruned when no closing of it can beat the
  best cycle found. The bound is the upper certificate's: with node norms |x|_v = |R_v x| in
  which every edge u -> v has ||R_v M_u R_u^-1|| <= gamma, a prefix of norm nu and j steps
  closes in r more to rho(product)^(1/(j+r)) <= (nu gamma^r)^(1/(j+r)); so the pruning never
  loses a cycle, and rho_low is the best cycle of length <= L exactly.
- rho_up: path-complete quadratic Lyapunov functions (Ahmadi, Jungers, Parrilo & Roozbehani,
  SIAM J. Control Optim. 2014; Philippe et al., Automatica 2016), P_v > 0 per node with
  M_u^T P_v M_u <= gamma^2 P_u on each edge u -> v, bisection on gamma
  (agents/path_complete.py, an SDP: the optional extra testudo[worst-case]); the bound given
  is the one the P_v certify, recomputed from them. Without the solver, or beyond its size,
  max over walks of length L of ||product||^(1/L) in the attack-free loop's Lyapunov norm.

A block with one mode (no unit changes it) has rho_low = rho_up = its spectral radius.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from testudo.agents import path_complete, worst_budget
from testudo.agents.chains import Chain, follower_groups
from testudo.agents.closure_mjls import attack_units, closure_layout, closure_system, closures
from testudo.agents.exact_floor import MAX_MODES, MAX_STATE, exact_floor, loop_outside
from testudo.agents.mjls import lyapunov
from testudo.agents.theory import check_theorem1, spectral_radius, steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario

CYCLE_LENGTH = 12  # L: the longest closed walk the lower bound searches
MAX_ENTRIES = 10_000_000  # matrix entries of the open prefixes one level may hold (80 MB)
NORM_PRODUCTS = 200_000  # walks the norm bound may enumerate (it picks its L from this)
LIFTED_STEPS = 4  # SDPs of the memory-2 graph, first at gamma just below 1 (the verdict)
FIRST_SEARCH = 6  # the short search whose best cycle starts the SDP's bisection
PRUNE_SLACK = 1e-12  # a prefix is kept when its bound is within this of the best cycle


class WorstCaseError(ValueError):
    """The worst case cannot be computed for this scenario: one line says why."""


@dataclasses.dataclass(frozen=True, eq=False)
class Block:
    """One diagonal block of the loop: its matrices per node of its automaton.

    Attributes:
        M: [node, k, k], the block's jump matrix at each joint state of its units.
        G: [node, node] bool, G[u, v]: v may follow u.
        hit: [node, unit] bool, the unit attacks at that node.
        units: the attack units (labels, see `unit_label`) of its axes, in product order.
    """

    M: np.ndarray
    G: np.ndarray
    hit: np.ndarray
    units: tuple[tuple[int, ...], ...]


@dataclasses.dataclass(frozen=True)
class Witness:
    """A periodic schedule: per unit, the attacked steps of one period.

    Attributes:
        period: its length.
        scope: "receiver" (units are receiver ids) or "link" (units are (sender, receiver)).
        attacked: (unit, steps) per unit attacked at least once, steps in 0..period-1.
    """

    period: int
    scope: str
    attacked: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]

    def to_dict(self) -> dict[str, Any]:
        """The `witness` object of the worst case's JSON: one row per attacked unit."""
        key = "receiver" if self.scope == "receiver" else "link"
        rows = [{key: u[0] if key == "receiver" else list(u), "steps": list(s)}
                for u, s in self.attacked]  # fmt: skip
        return {"period": self.period, "scope": self.scope, "attacked": rows}


@dataclasses.dataclass(frozen=True)
class BlockBounds:
    """One block's bounds: rho_low with its cycle (nodes), rho_up and its method."""

    rho_low: float
    rho_up: float
    method_up: str
    cycle: tuple[int, ...]
    searched: int  # the longest cycle length searched in full
    note: str = ""


@dataclasses.dataclass(frozen=True)
class WorstFloor:
    """The worst E||z_i - z_0 - f_i||^2 at step `horizon` (the mean over followers).

    Attributes:
        horizon: T.
        ms_error: the worst found (exact with method "exact").
        method: "exact" (every admissible schedule) or "beam B" (B candidates per node).
        schedule: (unit, attacked steps in 0..T-1) per unit attacked at least once.
        random_ms_error: the random attacker's exact E||e||^2 at T (None where the exact
            floor does not apply).
    """

    horizon: int
    ms_error: float
    method: str
    schedule: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]
    random_ms_error: float | None

    def to_dict(self) -> dict[str, Any]:
        """The `floor` object of the worst case's JSON."""
        return {
            "horizon": self.horizon,
            "ms_error": self.ms_error,
            "method": self.method,
            "schedule": [{"unit": list(u), "steps": list(s)} for u, s in self.schedule],
            "random_ms_error": self.random_ms_error,
        }


@dataclasses.dataclass(frozen=True)
class WorstCase:
    """The worst admissible attack's growth of the noise-free loop (module docstring).

    Attributes:
        rho_low, rho_up: bounds on the per-step growth of ||x|| under every schedule with
            bursts of at most d; rho_low is attained by `witness`.
        method_up: "sdp" (path-complete Lyapunov functions), "norms" (products of length L)
            or "exact" (no block has more than one mode).
        cycle_length_max: L, the longest cycle searched in full.
        modes: the largest block's automaton nodes (joint attack states); states: its size.
        max_burst: d.
        seconds: the wall time of the computation.
        verdict: one of the three sentences; kind: "stable", "broken" or "undecided".
        witness: the schedule of rho_low.
        bernoulli_growth: the random attacker's exact per-step growth of the RMS error
            (sqrt of the MJLS's E||x||^2 factor), None where the exact method does not apply.
        theorem1: Theorem 1's verdict (schur, rho_closed_loop, rho_observer).
        note: what limited a bound (a missing solver, a size), or "".
        floor: the finite-horizon worst with noise (agents/worst_floor.py), when computed.
        budgets: the [[attack.budget]] models the attacker keeps as well (agents/worst_budget.py).
    """

    rho_low: float
    rho_up: float
    method_up: str
    cycle_length_max: int
    modes: int
    states: int
    max_burst: int
    seconds: float
    verdict: str
    kind: str
    witness: Witness
    bernoulli_growth: float | None
    theorem1: dict[str, Any]
    note: str = ""
    floor: WorstFloor | None = None
    budgets: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The `worst_case` object of `testudo check --worst-case --json`."""
        out = dataclasses.asdict(self)
        out["witness"] = self.witness.to_dict()
        out["floor"] = None if self.floor is None else self.floor.to_dict()
        out["budgets"] = list(self.budgets)
        return out


def refusal(scenario: Scenario) -> str | None:
    """Why the worst case is not computed for `scenario` (None: it is)."""
    att = scenario.attack
    if att.windows:
        return ("the worst case is unbounded: attack.windows ignore the burst bound, so the "
                "attacker may cut every link for ever")  # fmt: skip
    if att.markov:
        return ("the worst case is unbounded: [[attack.markov]] has no burst bound, so the "
                "attacker may cut every link for ever")  # fmt: skip
    why = loop_outside(scenario)
    for name, on in (("periodic attacks", att.periodic), ("[[attack.schedule]]", att.schedule),
                     ("delays", att.delay), ("injection", att.inject),
                     ("replay", att.replay)):  # fmt: skip
        if on:
            why.append(name)
    if why:
        return "the worst case covers the built-in loop under bursts of at most d, not " + (
            ", ".join(why)
        )
    return worst_budget.budget_refusal(scenario)


def support_scenario(scenario: Scenario) -> Scenario:
    """The scenario whose attack chains have the worst attacker's support: every burst of at
    most d on its targets (alpha = 1/2 stands for any 0 < alpha < 1)."""
    attack = dataclasses.replace(scenario.attack, probability=0.5)
    return dataclasses.replace(scenario, attack=attack)


def blocks(scenario: Scenario) -> list[Block]:
    """The distinct diagonal blocks of the loop's jump matrices, each with its automaton."""
    why = refusal(scenario)
    if why is not None:
        raise WorstCaseError(why)
    sup = support_scenario(scenario)
    dyn = sup.dynamics
    try:
        K, _ = steady_state_kalman(np.array(dyn.A), DelayFreeTransform(dyn).C_bar,
                                   np.array(dyn.Q), np.array(dyn.R))  # fmt: skip
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise WorstCaseError("no steady-state Kalman gain (the Riccati equation failed)") from exc
    units = attack_units(sup)
    out: dict[bytes, Block] = {}
    for c in closures(sup):
        edges = {(i, j) for i in c for j, _ in sup.in_neighbours(i)}
        mine = [u for u in units if any(e in edges for e in u.edges)]
        modes = int(np.prod([len(u.chain.hit) for u in mine]))
        states = closure_layout(sup, c)[3]
        if modes > MAX_MODES or states > MAX_STATE:
            raise WorstCaseError(
                f"too large for the worst case: {modes} modes (limit {MAX_MODES}) and {states} "
                f"states (limit {MAX_STATE}) in the largest closure"
            )
        sys = closure_system(sup, c, K)
        labels = [_label(sup, u.edges) for u in mine]
        for b in _split_blocks(sys.M, [u.chain for u in mine], labels):
            b = _budgeted(sup, b, states)
            out.setdefault(b.M.tobytes() + b.G.tobytes(), b)
    return list(out.values())


def _budgeted(scenario: Scenario, b: Block, states: int) -> Block:
    """The block over the product of its units' burst and budget automata
    (agents/worst_budget.py); the block itself where no budget reaches its units."""
    try:
        refined = worst_budget.refine(scenario, b.M, b.units)
    except ValueError as exc:
        raise WorstCaseError(f"too large for the worst case: {exc}") from None
    if refined is None:
        return b
    M, G, hit = refined
    if len(M) > MAX_MODES:
        raise WorstCaseError(
            f"too large for the worst case: {len(M)} modes of the bursts and budgets' "
            f"automaton (limit {MAX_MODES}) and {states} states in the largest closure"
        )
    return Block(M, G, hit, b.units)


def _label(scenario: Scenario, edges: tuple[tuple[int, int], ...]) -> tuple[int, ...]:
    """A unit as the witness names it: (receiver,) or (sender, receiver)."""
    if scenario.attack.scope == "receiver":
        return (edges[0][0],)
    return (edges[0][1], edges[0][0])


def _split_blocks(M: np.ndarray, chains: list[Chain], labels: list) -> list[Block]:
    """The strongly connected blocks of M's pattern, each over the units that change it."""
    sizes = tuple(len(ch.hit) for ch in chains)
    pattern = (np.abs(M) > 0).any(axis=0)
    out = []
    for idx in follower_groups(pattern):
        sub = M[:, idx][:, :, idx].reshape(*sizes, len(idx), len(idx))
        keep = [ax for ax in range(len(sizes)) if (sub != sub.take([0], axis=ax)).any()]
        for ax in reversed(range(len(sizes))):
            if ax not in keep:
                sub = sub.take(0, axis=ax)
        G = np.ones((1, 1), dtype=bool)
        hit = np.zeros((1, 0), dtype=bool)
        for ax in keep:
            ch = chains[ax]
            G = np.kron(G, ch.P > 0).astype(bool)
            hit = np.concatenate([np.repeat(hit, len(ch.hit), axis=0),
                                  np.tile(ch.hit, len(hit))[:, None]], axis=1)  # fmt: skip
        Mb = np.ascontiguousarray(sub.reshape(-1, len(idx), len(idx)))
        out.append(Block(Mb, G, hit, tuple(labels[ax] for ax in keep)))
    return out


def node_norms(M: np.ndarray) -> np.ndarray:
    """R with P = R^T R, P the attack-free mode's Lyapunov matrix (M_0^T P M_0 - P = -I), the
    identity where M_0 is not Schur: the fallback's norm |x| = |R x|."""
    k = M.shape[1]
    if spectral_radius(M[0]) >= 1 - 1e-9:
        return np.eye(k)
    P = lyapunov(M[0].T, np.eye(k))
    return np.linalg.cholesky((P + P.T) / 2).T


def norm_bound(b: Block, R: np.ndarray, limit: int = NORM_PRODUCTS) -> tuple[float, int]:
    """max over walks of length L of ||R product R^-1||^(1/L) (2-norm), L as long as the walks
    stay within `limit`: (bound, L). Every walk of length q L is L-walks end to end."""
    E = R[None] @ b.M @ np.linalg.inv(R)[None]  # the step from each node, in the norm
    N = len(b.M)
    deg = max(1, int(b.G.sum(axis=1).max()))
    L = 1
    while N * deg ** (L + 1) <= limit and L < CYCLE_LENGTH:
        L += 1
    T = E.copy()  # products of the walks that end at `at`
    at = np.arange(N)
    for _ in range(L - 1):
        src, nxt = np.nonzero(b.G[at])
        T = E[nxt] @ T[src]
        at = nxt
    return float(np.linalg.norm(T, 2, axis=(1, 2)).max() ** (1.0 / L)), L


def lower_bound(
    b: Block, R: np.ndarray, gamma: float, L: int = CYCLE_LENGTH
) -> tuple[float, tuple[int, ...], int]:
    """The best closed walk of length <= L: (rho(product)^(1/length), its nodes, the length
    searched in full). R: [node, k, k] node norms in which every edge's step is <= gamma (the
    upper bound's certificate); a prefix is pruned by it (module docstring). Each cycle is met
    once per rotation that starts at its lowest node."""
    N, k = len(b.M), b.M.shape[1]
    Rinv = np.linalg.inv(R)
    best, cycle, searched = 0.0, (), L
    cap = max(1, MAX_ENTRIES // (k * k))
    for u0 in range(N):
        # level j: prefixes u0 .. u_j (matrices of u0 .. u_{j-1} applied), T = R_uj Pi R_u0^-1
        T = np.eye(b.M.shape[1])[None]
        at = np.array([u0])
        path = np.array([[u0]])
        for j in range(1, L + 1):
            src, nxt = np.nonzero(b.G[at] & (np.arange(N) >= u0)[None])
            if not len(src):
                break
            step = R[nxt] @ b.M[at[src]] @ Rinv[at[src]]
            T, at, path = step @ T[src], nxt, np.concatenate([path[src], nxt[:, None]], axis=1)
            closed = at == u0
            if closed.any():
                rho = np.abs(np.linalg.eigvals(T[closed])).max(axis=1) ** (1.0 / j)
                i = int(np.argmax(rho))
                if rho[i] > best * (1 + 1e-14):
                    best, cycle = float(rho[i]), tuple(int(v) for v in path[closed][i][:-1])
            if j == L:
                break
            keep = _open(np.linalg.norm(T, "fro", axis=(1, 2)), j, L, gamma, best)
            if keep.any() and not keep.all():  # the Frobenius norm is >= the 2-norm: recheck
                keep[keep] = _open(np.linalg.norm(T[keep], 2, axis=(1, 2)), j, L, gamma, best)
            T, at, path = T[keep], at[keep], path[keep]
            if len(T) > cap:  # cycles longer than j from u0 are not all searched
                searched = min(searched, j)
                break
    return best, cycle, searched


def _open(nu: np.ndarray, j: int, L: int, gamma: float, best: float) -> np.ndarray:
    """Prefixes of norm nu after j steps that may still close to a cycle beating `best`:
    log (nu gamma^r)^(1/(j+r)) for r = 1..L-j is a ratio of linear functions of r, monotone,
    so its two ends decide."""
    with np.errstate(divide="ignore"):
        lnu, lg = np.log(nu), math.log(max(gamma, 1e-300))
    target = math.log(best) + PRUNE_SLACK if best > 0 else -math.inf
    first, last = (lnu + lg) / (j + 1), (lnu + (L - j) * lg) / L
    return np.maximum(first, last) > target


def block_bounds(b: Block, L: int = CYCLE_LENGTH, *, sdp: bool = True) -> BlockBounds:
    """rho_low and rho_up of one block (module docstring)."""
    if len(b.M) == 1:
        r = spectral_radius(b.M[0])
        return BlockBounds(r, r, "exact", (0,), L)
    R0 = node_norms(b.M)
    up, _ = norm_bound(b, R0)
    method, note = "norms", ""
    R = np.broadcast_to(R0, b.M.shape)
    gamma = float(np.linalg.norm(R0 @ b.M @ np.linalg.inv(R0), 2, axis=(1, 2)).max())
    # a first search, short, pruned by the norms: the bisection starts from its cycle
    low, cycle, searched = lower_bound(b, R, gamma, min(L, FIRST_SEARCH))
    cert = None
    if sdp and up > low * (1 + path_complete.TOLERANCE):
        cert, note = path_complete.certify(b.M, b.G, low, up)
    if cert is not None and cert.gamma <= up:
        up, method, R, gamma = cert.gamma, "sdp", cert.R, cert.gamma
        if low < 1 <= up:  # undecided: the graph of memory 2 is tighter (and larger)
            Ml, Gl = path_complete.lift(b.M, b.G, 2)
            lifted, _ = path_complete.certify(Ml, Gl, low, up, first=1 - 1e-6,
                                              max_steps=LIFTED_STEPS)  # fmt: skip
            if lifted is not None and lifted.gamma < up:
                up = lifted.gamma  # its node norms are per walk: the search keeps R
    if L > FIRST_SEARCH:
        low, cycle, searched = lower_bound(b, R, gamma, L)
    return BlockBounds(low, max(up, low), method, cycle, searched, note)


def verdict(low: float, up: float, d: int, within: str = "") -> tuple[str, str]:
    """(kind, sentence) as the issue words them; `within`: the budgets kept as well, as
    " and within budget[0]" (agents/worst_budget.py), or ""."""
    bound = f"bursts of at most {d}{within}"
    if up < 1:
        return "stable", f"stable against every attack with {bound} (rho <= {up:.6g} < 1)"
    if low >= 1:
        return "broken", f"broken: this schedule, with {bound}, grows as {low:.6g} >= 1"
    return "undecided", f"undecided: rho in [{low:.6g}, {up:.6g}]"


def _witness(scenario: Scenario, b: Block, cycle: tuple[int, ...]) -> Witness:
    scope = scenario.attack.scope
    rows = []
    for k, unit in enumerate(b.units):
        steps = tuple(t for t, v in enumerate(cycle) if b.hit[v, k])
        if steps:
            rows.append((unit, steps))
    rows.sort()
    return Witness(max(1, len(cycle)), scope, tuple(rows))


def worst_case(
    scenario: Scenario, *, cycle_length: int = CYCLE_LENGTH, sdp: bool = True
) -> WorstCase:
    """The bounds, the witness and the verdict for `scenario` (module docstring).

    Args:
        scenario: the scenario; its attack's max_burst is d, its targets and scope the units.
        cycle_length: L, the longest cycle the lower bound searches.
        sdp: use the path-complete SDP for rho_up where it is installed and small enough.

    Raises:
        WorstCaseError: one line, where the worst case is unbounded or not covered.
    """
    t0 = time.perf_counter()
    parts = blocks(scenario)
    found = [block_bounds(b, cycle_length, sdp=sdp) for b in parts]
    top = int(np.argmax([f.rho_low for f in found]))
    low = found[top].rho_low
    up = max(f.rho_up for f in found)
    method = max(found, key=lambda f: f.rho_up).method_up  # the method that gave rho_up
    d = scenario.attack.max_burst
    kind, sentence = verdict(low, up, d, worst_budget.within(scenario))
    th = check_theorem1(scenario)
    floor = exact_floor(scenario, settle=False)
    growth = None if floor.ms_growth is None else math.sqrt(floor.ms_growth)
    big = max(parts, key=lambda b: (len(b.M), b.M.shape[1]))
    notes = sorted({f.note for f in found if f.note})
    return WorstCase(
        rho_low=low,
        rho_up=up,
        method_up=method,
        cycle_length_max=min(f.searched for f in found),
        modes=len(big.M),
        states=big.M.shape[1],
        max_burst=d,
        seconds=time.perf_counter() - t0,
        verdict=sentence,
        kind=kind,
        witness=_witness(scenario, parts[top], found[top].cycle),
        bernoulli_growth=growth,
        theorem1={
            "schur": th.schur,
            "rho_closed_loop": th.rho_closed_loop,
            "rho_observer": th.rho_observer,
        },
        note="; ".join(notes),
        budgets=tuple(b.name for b in scenario.attack.budget),
    )
