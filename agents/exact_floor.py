"""The exact noise floor under attack: stationary second moments of the whole attacked loop.

The loop of agents/batched.py in the leader frame (offsets taken off: (A - I) f_i = 0), with
the steady-state Kalman gain K of (6), is a Markov jump linear system (MJLS)

    x(k+1) = M_theta(k) x(k) + c_theta(k) + G_theta(k) n(k),    n(k) = (v_a(k), w_a(k)),

theta(k) the attack pattern of step k. Its state x(k), at the start of step k:

- e_i = z_i - z_0 - f_i per follower (3), (5);
- eps_a = z_a - x^_a(k|k-1) per agent, leader included: the filter's error (6), which no
  attack touches (it keeps the jump matrices block triangular);
- the history w_a(k-1), ..., w_a(k-h2) per agent: the coloured noise of y~ (4), which the
  filter ignores (it uses R as is), as the code does;
- w_0(k-1): the leader's step z_0(k) - A z_0(k-1) - B_bar u_0, which the copies lose;
- per edge j -> i, the receiver's copy of x^_j (7)-(8); with "hold" also the sender's input
  of its last delivered packet and each follower's u_i(k-1); with "none" d_0 = z_0(k) -
  z_0(k-1) (and z_0 itself unless A = I): a stale copy loses the leader's absolute motion.

Per step (the order of agents/batched.py): Kalman update x^(k|k) = xp + K (C_bar (e - omega)
+ v - C_bar xp), omega = sum_p A^p w(k-1-p); a delivered copy becomes x^_j(k|k), a dropped one
is propagated ("predict": A x - w_0(k-1), "hold": + B_bar u_j, "none": - d_0); u_i by (9);
e and xp advance by (5) and the filter's predict, both less w_0(k).

The modes are the attack chains that are Markov (agents/chains.py): per receiver (scope
"receiver") or per link (scope "link"), the Bernoulli run length 0..d and the Gilbert-Elliott
chains. With S_theta = E[x x^T 1{theta}] and q_theta = E[x 1{theta}] (Costa, Fragoso & Marques,
"Discrete-time Markov jump linear systems", ch. 3, Prop. 3.35, and ch. 4 for the noise):

    q'_theta = M_theta t_theta + pi_theta c_theta,
    S'_theta = M_theta T_theta M_theta^T + M_theta t_theta c_theta^T + c_theta t_theta^T
               M_theta^T + pi_theta (c_theta c_theta^T + G_theta Sigma G_theta^T),

T_theta = sum_s P(s -> theta) S_s (and t likewise), pi the modes' distribution. The loop is
mean-square stable iff the spectral radius of the homogeneous part is below 1 (ch. 3, Th.
3.9); then the map has one fixed point, the stationary second moment (agents/mjls.py), found by
iteration (one mode: the Lyapunov equation, by doubling). The floor is the trace of its e
blocks, averaged over the followers.

The jump matrices are block triangular over the strongly connected groups of the follower
graph, so follower i's second moment needs only i's upstream closure (its group and every
group that reaches it) and the chains of the receivers in it: the sinks' closures are solved,
one by one. Limits: MAX_MODES joint modes and MAX_STATE states per closure.

The simulator's filter starts from P0 with a time-varying gain K(k); K(k) tends to the
steady-state K of the Riccati equation, so the floor is the same; the transient from x0 and
P0 (`settle_step`) uses K(k) itself. It assumes every sender heard from step 0 (the engine
leaves a sender out of (9) until its first packet, at most d steps), and Gilbert-Elliott
chains that start from the chain's step, not from "good": both touch the first steps only.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from testudo.agents.chains import Chain, follower_groups
from testudo.agents.mjls import Moments, NoisyJumpSystem, Split, mode_free, stationary
from testudo.agents.theory import steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario

MAX_MODES = 1024  # joint attack modes of one closure
MAX_STATE = 96  # states of one closure's MJLS
SETTLE_FRACTION = 0.01  # settle_step: |E||e||^2 - floor| <= this share of the floor
MAX_SETTLE = 20_000
MEASURED = "measured"  # the floor is measured (agents/precision.py says by which Monte Carlo)


@dataclasses.dataclass(frozen=True)
class Unit:
    """One attack chain of the loop and the edges (receiver, sender) it drops when it hits."""

    chain: Chain
    edges: tuple[tuple[int, int], ...]
    run: np.ndarray  # per chain state, its Bernoulli run length (-1: not a Bernoulli state)


def loop_outside(scenario: Scenario) -> list[str]:
    """What of `scenario`'s loop is beyond the built-in one that the jump matrices model:
    another compensation, a [protocol] controller, the detector."""
    why = []
    if scenario.compensation not in ("predict", "hold", "none"):
        why.append(f"compensation {scenario.compensation!r}")
    if scenario.controller is not None:
        why.append(f"the [protocol] controller {scenario.controller.name}")
    if scenario.detector.kind != "none":
        why.append("the detector")
    return why


def not_exact(scenario: Scenario) -> str | None:
    """Why the exact floor does not apply to `scenario` (None: it applies)."""
    att = scenario.attack
    why = loop_outside(scenario)
    for name, on in (("windows", att.windows), ("periodic attacks", att.periodic),
                     ("schedules", att.schedule),
                     ("the budget model", att.budget), ("delays", att.delay),
                     ("injection", att.inject), ("replay", att.replay)):  # fmt: skip
        if on:
            why.append(name)
    if any(m.reach.start or m.reach.stop is not None for m in att.markov):
        why.append("a Gilbert-Elliott chain with start/stop")
    if why:
        return ", ".join(why) + ": not a stationary Markov chain of the built-in loop"
    return None


def attack_units(scenario: Scenario) -> list[Unit]:
    """Every attack chain: the Bernoulli run length per receiver or per link (targets only)
    and each Gilbert-Elliott chain per unit; a link's and a receiver's chains are combined."""
    att = scenario.attack
    by_unit: dict[Any, Chain] = {}
    runs: dict[Any, np.ndarray] = {}

    def add(unit: Any, chain: Chain, run: np.ndarray) -> None:
        if unit in by_unit:  # the Bernoulli chain comes first: its run is the slow index
            run = np.repeat(runs[unit], len(chain.hit))
            chain = by_unit[unit].combined(chain)
        by_unit[unit], runs[unit] = chain, run

    pairs = [(r.id, s) for r in scenario.agents[1:] for s, _ in scenario.in_neighbours(r.id)]
    if att.probability > 0 and att.max_burst > 0:
        for i in att.targets:
            units = [i] if att.scope == "receiver" else [(i, s) for r, s in pairs if r == i]
            for u in units:
                add(
                    u, Chain.bernoulli(att.probability, att.max_burst), np.arange(att.max_burst + 1)
                )
    for m in att.markov:
        ge = Chain.gilbert_elliott(m.p, m.r, m.loss_good, m.loss_bad)
        for u in m.reach.units:
            add(u if isinstance(u, int) else (u[1], u[0]), ge, np.full(len(ge.hit), -1))
    out = []
    for u, chain in by_unit.items():
        if isinstance(u, int):
            out.append(Unit(chain, tuple((r, s) for r, s in pairs if r == u), runs[u]))
        else:
            out.append(Unit(chain, (u,), runs[u]))
    return [x for x in out if x.edges and x.chain.hit.any()]


def _closure_layout(scenario: Scenario, closure: Sequence[int]):
    """Edges into the closure (receiver, sender) and the state's slices."""
    dyn, mode = scenario.dynamics, scenario.compensation
    n, m, h2 = dyn.n, dyn.m, dyn.h2
    agents = [0, *closure]
    edges = [(i, j) for i in closure for j, _ in scenario.in_neighbours(i)]
    layout: dict[tuple, slice] = {}
    pos = 0

    def put(key: tuple, width: int) -> None:
        nonlocal pos
        layout[key] = slice(pos, pos + width)
        pos += width

    for i in closure:
        put(("e", i), n)
    for a in agents:
        put(("eps", a), n)
        for p in range(h2):
            put(("hist", a, p), n)
    put(("w0prev",), n)
    for q in edges:
        put(("est", q), n)
    if mode == "hold":
        for q in edges:
            put(("lu", q), m)
        for a in agents:  # u_a(k-1) less u_0: -u_0 before step 0 (u(-1) = 0, (1))
            put(("uprev", a), m)
    attacked = any(set(u.edges) & set(edges) for u in attack_units(scenario))
    if mode == "none" and attacked:  # a stale copy loses the leader's absolute motion
        put(("d0",), n)
        if not np.array_equal(np.array(dyn.A), np.eye(n)):
            put(("z0",), n)
    return agents, edges, layout, pos


def closure_system(scenario: Scenario, closure: Sequence[int], K: np.ndarray) -> NoisyJumpSystem:
    """The MJLS of one upstream-closed set of followers (1-based ids), Kalman gain K (zero:
    no update, the steps k < h2 of (1))."""
    return ClosureFamily.of(scenario, closure).at(K)


def _closure_parts(
    scenario: Scenario, closure: Sequence[int], K: np.ndarray, step_k: int | None = None
) -> tuple:
    """(M, c, G, Sigma, P, e_index) of one closure at gain K (agents/batched.py's loop).

    step_k: at that early step, leave out of (9) each sender not heard yet, as the engine
    does: an edge whose Bernoulli chain has hit every step so far (run length step_k + 1).
    """
    dyn, mode = scenario.dynamics, scenario.compensation
    n, l, h2 = dyn.n, dyn.l, dyn.h2
    A = np.array(dyn.A)
    tf = DelayFreeTransform(dyn)
    Bb, Cb = tf.B_bar, tf.C_bar
    u0 = np.array(scenario.leader_input, dtype=float)
    agents, edges, L, s = _closure_layout(scenario, closure)
    weight = {(i, j): w for i in closure for j, w in scenario.in_neighbours(i)}
    gains = {a.id: np.array(a.gain) for a in scenario.agents[1:]}
    Ap = [np.linalg.matrix_power(A, p) for p in range(h2)]
    nv = len(agents) * (l + n)
    units = [u for u in attack_units(scenario) if any(e in edges for e in u.edges)]

    def blk(x: np.ndarray, key: tuple) -> np.ndarray:
        return x[L[key]]

    def step(
        x: np.ndarray, noise: np.ndarray, one: np.ndarray, dropped: dict, heard: dict
    ) -> np.ndarray:
        """x(k+1) for state columns x [s, b], noise columns [nv, b], the constant `one` [b];
        per edge, [b] masks: its packet dropped, its sender heard (every mode at once)."""
        b = x.shape[1]
        v = {a: noise[k * l : (k + 1) * l] for k, a in enumerate(agents)}
        w = {a: noise[len(agents) * l + k * n : len(agents) * l + (k + 1) * n]
             for k, a in enumerate(agents)}  # fmt: skip
        zero = np.zeros((n, b))
        e = {0: zero, **{i: blk(x, ("e", i)) for i in closure}}
        post = {}
        err = {}  # z_a - x^_a(k|k)
        for a in agents:
            eps = blk(x, ("eps", a))
            omega = sum((Ap[p] @ blk(x, ("hist", a, p)) for p in range(h2)), zero)
            err[a] = eps - K @ (Cb @ (eps - omega) + v[a])  # (4), (6)
            post[a] = e[a] - err[a]
        w0prev = blk(x, ("w0prev",))
        out = np.zeros((s, b))
        est = {}
        for q in edges:
            i, j = q
            old = blk(x, ("est", q))
            if mode == "predict":
                prop = A @ old - w0prev  # (7)-(8), u^ = u_0
            elif mode == "hold":
                prop = A @ old + Bb @ blk(x, ("lu", q)) - w0prev
            elif ("d0",) in L:
                prop = old - blk(x, ("d0",))
            else:  # no attack reaches the closure: a copy is never stale
                prop = old
            est[q] = np.where(dropped[q], prop, post[j])
            out[L[("est", q)]] = est[q]
            if mode == "hold":
                sent = blk(x, ("uprev", j))
                out[L[("lu", q)]] = np.where(dropped[q], blk(x, ("lu", q)), sent)
        u = {0: np.zeros((dyn.m, b))}
        for i in closure:  # (9) in the leader frame: u_0 cancels
            drive = sum(
                (weight[q] * heard[q] * (est[q] - post[i]) for q in edges if q[0] == i), zero
            )
            u[i] = gains[i] @ drive
            out[L[("e", i)]] = A @ e[i] + Bb @ u[i] + w[i] - w[0]  # (5)
            if mode == "hold":
                out[L[("uprev", i)]] = u[i]
        if mode == "hold":
            out[L[("uprev", 0)]] = u[0]
        for a in agents:
            out[L[("eps", a)]] = A @ err[a] + w[a]  # (5) less the filter's predict
            if h2:
                out[L[("hist", a, 0)]] = w[a]
                for p in range(1, h2):
                    out[L[("hist", a, p)]] = blk(x, ("hist", a, p - 1))
        out[L[("w0prev",)]] = w[0]
        if ("d0",) in L:  # z_0(k+1) - z_0(k) = (A - I) z_0(k) + B_bar u_0 + w_0(k)
            drift = (Bb @ u0)[:, None] * one + w[0]
            z0 = blk(x, ("z0",)) if ("z0",) in L else None
            out[L[("d0",)]] = drift if z0 is None else (A - np.eye(n)) @ z0 + drift
            if z0 is not None:
                out[L[("z0",)]] = A @ z0 + drift
        return out

    sigma = np.zeros((nv, nv))
    R, Q = np.array(dyn.R), np.array(dyn.Q)
    for k in range(len(agents)):
        sigma[k * l : (k + 1) * l, k * l : (k + 1) * l] = R
        o = len(agents) * l + k * n
        sigma[o : o + n, o : o + n] = Q
    # One call for every mode: per mode the columns of M, then c (the constant 1), then G (a
    # unit noise each); the modes' drops and heard senders as masks over the columns.
    thetas = list(itertools.product(*(range(len(u.chain.hit)) for u in units)))
    width = s + 1 + nv
    cols = len(thetas) * width
    dropped = {q: np.zeros(cols, dtype=bool) for q in edges}
    heard = {q: np.ones(cols) for q in edges}
    for k, theta in enumerate(thetas):
        span = slice(k * width, (k + 1) * width)
        for u, st in zip(units, theta, strict=True):
            for q in u.edges:
                if q in dropped:
                    dropped[q][span] |= bool(u.chain.hit[st])
                    if step_k is not None and u.run[st] == step_k + 1:
                        heard[q][span] = 0.0
    x = np.tile(np.eye(s, width), len(thetas))
    noise = np.tile(np.eye(nv, width, s + 1), len(thetas))
    one = np.tile(np.eye(1, width, s)[0], len(thetas))
    out = step(x, noise, one, dropped, heard).reshape(s, len(thetas), width).transpose(1, 0, 2)
    e_index = {i: L[("e", i)] for i in closure}
    P = tuple(u.chain.P for u in units)
    M, c, G = out[:, :, :s].copy(), out[:, :, s].copy(), out[:, :, s + 1 :].copy()
    return M, c, G, sigma, P, e_index


@dataclasses.dataclass(frozen=True, eq=False)
class ClosureFamily:
    """One closure's MJLS as a function of the Kalman gain: M, c and G are affine in K (K
    enters once, in the update (6)), so the filter's K(k) from P0 costs one sum per step."""

    base: tuple  # (M, c, G) at K = 0
    slopes: tuple  # per entry (a, b) of K: (M, c, G) at K = E_ab less the base
    sigma: np.ndarray
    P: tuple[np.ndarray, ...]
    e_index: dict[int, slice]

    @classmethod
    def of(cls, scenario: Scenario, closure: Sequence[int]) -> ClosureFamily:
        """One closure's MJLS as an affine function of the Kalman gain K.

        Args:
            scenario: the scenario.
            closure: the agents of the closure (a receiver and what it depends on).
        """
        dyn = scenario.dynamics
        zero = np.zeros((dyn.n, dyn.l))
        M0, c0, G0, sigma, P, e_index = _closure_parts(scenario, closure, zero)
        slopes = []
        for a, b in itertools.product(range(dyn.n), range(dyn.l)):
            E = zero.copy()
            E[a, b] = 1.0
            M1, c1, G1 = _closure_parts(scenario, closure, E)[:3]
            slopes.append((M1 - M0, c1 - c0, G1 - G0))
        return cls((M0, c0, G0), tuple(slopes), sigma, P, e_index)

    def at(self, K: np.ndarray) -> NoisyJumpSystem:
        """The MJLS at Kalman gain K: the base plus K's entries times their slopes.

        Args:
            K: [n, l] the Kalman gain of the step.
        """
        M, c, G = (x.copy() for x in self.base)
        for k, (dM, dc, dG) in zip(K.ravel(), self.slopes, strict=True):
            if k:
                M += k * dM
                c += k * dc
                G += k * dG
        W = G @ self.sigma @ np.transpose(G, (0, 2, 1))
        return NoisyJumpSystem(M, c, W, self.P, self.e_index)


def initial_state(scenario: Scenario, sys_layout: dict, size: int) -> np.ndarray:
    """x(0) in the leader frame: e_i = x0_i - x0_0 - f_i, eps = 0 (x^(0) = x(0), as the engine
    starts), u(-1) = 0 (relative: -u_0); the copies are unused until their sender is heard."""
    x0 = {a.id: np.array(a.x0, dtype=float) - np.array(a.offset) for a in scenario.agents}
    rel = {a: x0[a] - x0[0] for a in x0}
    s0 = np.zeros(size)
    for key, sl in sys_layout.items():
        if key[0] == "e":
            s0[sl] = rel[key[1]]
        elif key[0] == "uprev":
            s0[sl] = -np.array(scenario.leader_input, dtype=float)
        elif key[0] == "z0":
            s0[sl] = x0[0]
    return s0


@dataclasses.dataclass(frozen=True)
class ExactFloor:
    """The exact stationary floor of one scenario under its attack (or why there is none).

    Attributes:
        floor: stationary E||z_i - z_0 - f_i||^2 averaged over followers (the units of the
            tail of simulate's ms_consensus_error); None: does not apply or does not exist.
        per_follower: the same per follower, ids 1..N in order (empty when floor is None).
        ms_growth: per-step growth of E||x||^2 of the noise-free loop with its observer,
            the worst closure's (>= 1: not mean-square stable, no floor).
        settle_step: first step from which E||e||^2 (from x0 and P0, the filter's K(k)) stays
            within SETTLE_FRACTION of the floor.
        method: "exact", or the Monte Carlo that measures the floor instead.
        modes, states: the largest closure's joint modes and state size.
        reason: one sentence on what was done, or why not.
    """

    floor: float | None
    per_follower: tuple[float, ...]
    ms_growth: float | None
    settle_step: int | None
    method: str
    modes: int
    states: int
    reason: str

    @property
    def exists(self) -> bool:
        """Whether there is an exact floor (the closures are mean-square stable)."""
        return self.floor is not None

    def to_json(self) -> dict[str, Any]:
        """The floor as JSON (`testudo check --json`'s floor_exact keys)."""
        out = dataclasses.asdict(self)
        out["per_follower"] = list(self.per_follower)
        return out


def _structure_key(scenario: Scenario, closure: Sequence[int], units: Sequence[Unit]) -> tuple:
    """What a closure's MJLS depends on, its followers by position (equal keys: one system)."""
    pos = {0: 0, **{f: k + 1 for k, f in enumerate(closure)}}
    edges = {(i, j) for i in closure for j, _ in scenario.in_neighbours(i)}
    agent = {a.id: a for a in scenario.agents}
    own = tuple(
        (
            np.asarray(agent[i].gain).tobytes(),
            tuple((pos[j], w) for j, w in scenario.in_neighbours(i)),
        )
        for i in closure
    )
    chains = tuple(
        (u.chain.P.tobytes(), u.chain.hit.tobytes(), u.run.tobytes(),
         tuple(sorted((pos[i], pos[j]) for i, j in u.edges)))
        for u in units
        if set(u.edges) & edges
    )  # fmt: skip
    return own, chains


def closures(scenario: Scenario) -> list[tuple[int, ...]]:
    """Per sink group of the follower graph, its upstream closure (1-based ids, sorted)."""
    adj = scenario.adjacency
    N = adj.shape[0]
    reach = (adj.T != 0) | np.eye(N, dtype=bool)
    for k in range(N):
        reach |= reach[:, [k]] & reach[[k], :]
    out = []
    for g in follower_groups(adj):
        downstream = [j for j in range(N) if reach[g[0], j] and j not in g]
        if not downstream:
            out.append(tuple(sorted(j + 1 for j in range(N) if reach[j, g[0]])))
    return out


def _none(method: str, reason: str, growth=None, modes=0, states=0) -> ExactFloor:
    return ExactFloor(None, (), growth, None, method, modes, states, reason)


def exact_floor(scenario: Scenario, *, settle: bool = True) -> ExactFloor:
    """The stationary floor of the attacked loop, exact (see the module docstring)."""
    why = not_exact(scenario)
    if why is not None:
        return _none(MEASURED, why)
    dyn = scenario.dynamics
    N = scenario.n_followers
    tf = DelayFreeTransform(dyn)
    try:
        K, _ = steady_state_kalman(np.array(dyn.A), tf.C_bar, np.array(dyn.Q), np.array(dyn.R))
    except (np.linalg.LinAlgError, ValueError):
        return _none(MEASURED, "no steady-state Kalman gain (the Riccati equation failed)")
    units = attack_units(scenario)
    cls = closures(scenario)
    sizes = []
    for c in cls:
        edges = {(i, j) for i in c for j, _ in scenario.in_neighbours(i)}
        modes = int(np.prod([len(u.chain.hit) for u in units if set(u.edges) & edges]))
        sizes.append((modes, _closure_layout(scenario, c)[3]))
    big_m, big_s = max(m for m, _ in sizes), max(s for _, s in sizes)
    if big_m > MAX_MODES or big_s > MAX_STATE:
        return _none(
            MEASURED,
            f"too large for the exact method: {big_m} modes (limit {MAX_MODES}) and "
            f"{big_s} states (limit {MAX_STATE}) in the largest closure",
            modes=big_m,
            states=big_s,
        )
    # One system per distinct closure: the paper's two branches are one problem.
    keys = {c: _structure_key(scenario, c, units) for c in cls}
    systems: dict[tuple, NoisyJumpSystem] = {}
    for c in cls:
        if keys[c] not in systems:
            M, cc, G, sigma, P, e_index = _closure_parts(scenario, c, K)
            W = G @ sigma @ np.transpose(G, (0, 2, 1))
            systems[keys[c]] = NoisyJumpSystem(M, cc, W, P, e_index)
    rates = {key: sys.growth() for key, sys in systems.items()}
    worst = max(rates.values())
    if not worst < 1:
        return _none(
            "exact",
            f"not mean-square stable under the attack (E||x||^2 x{worst:.6g} per step): no floor",
            worst,
            big_m,
            big_s,
        )
    per = np.full(N, np.nan)
    for key, sys in systems.items():
        S = stationary(sys)
        by_position = [float(np.trace(S[sl, sl])) for sl in sys.e_index.values()]
        for c in (c for c in cls if keys[c] == key):
            for i, v in zip(c, by_position, strict=True):
                per[i - 1] = v  # a follower in two closures: the same value in both
    floor = float(per.mean())
    step = _transient(scenario, MAX_SETTLE, floor) if settle else None
    return ExactFloor(
        floor,
        tuple(float(v) for v in per),
        worst,
        step,
        "exact",
        big_m,
        big_s,
        f"stationary second moment of the attacked loop's MJLS ({len(cls)} closure(s), "
        f"at most {big_m} modes and {big_s} states)",
    )


def transient(scenario: Scenario, steps: int) -> np.ndarray:
    """[k] E||z_i - z_0 - f_i||^2 averaged over followers, k = 0..steps-1, from x0 and P0 with
    the filter's time-varying K(k) (the engine's), every sender heard from step 0."""
    return _transient(scenario, steps, None)


def settle_step(scenario: Scenario, floor: float) -> int | None:
    """First step from which the transient stays within SETTLE_FRACTION of `floor`."""
    return _transient(scenario, MAX_SETTLE, floor)


def _first_moments(sys: NoisyJumpSystem, x0: np.ndarray):
    """The moments of x(0), every chain in its first state: by blocks where the filters'
    errors are mode-free (mjls.Moments), else per mode (S, q, pi)."""
    first = np.eye(1, len(sys.M))[0]
    a, b = mode_free(sys)
    if a.size and b.size:
        return Moments.start(x0, first, a, b)
    return np.outer(x0, x0)[None] * first[:, None, None], x0 * first[:, None], first


def _transient(scenario: Scenario, steps: int, floor: float | None):
    dyn = scenario.dynamics
    A, Q, R = np.array(dyn.A), np.array(dyn.Q), np.array(dyn.R)
    Cb = DelayFreeTransform(dyn).C_bar
    N = scenario.n_followers
    state = []
    units = attack_units(scenario)
    families: dict[tuple, ClosureFamily] = {}
    for c in closures(scenario):
        _, _, L, s = _closure_layout(scenario, c)
        x0 = initial_state(scenario, L, s)
        key = _structure_key(scenario, c, units)
        fam = families[key] = families.get(key) or ClosureFamily.of(scenario, c)
        state.append([fam, None, None, c, x0, None, key])
    early = max((int(u.run.max()) for u in attack_units(scenario)), default=0)
    P = np.array(dyn.P0, dtype=float)
    K_last, out, last_out = None, [], 0
    for k in range(steps):
        measure = k >= dyn.h2
        K = P @ Cb.T @ np.linalg.inv(Cb @ P @ Cb.T + R) if measure else np.zeros((dyn.n, dyn.l))
        same = K_last is not None and np.abs(K - K_last).max() <= 1e-13 * np.abs(K).max()
        ms = np.zeros(N)
        built: dict[tuple, tuple] = {}  # equal closures: one system (by position) a step
        for st in state:
            fam, sys, mom, c, x0, split, key = st
            if key in built:
                sys, split = built[key]
            elif k < early:  # senders not heard yet: their own jump matrices
                M, cc, G, sigma, Ps, e_index = _closure_parts(scenario, c, K, k)
                W = G @ sigma @ np.transpose(G, (0, 2, 1))
                sys, split = NoisyJumpSystem(M, cc, W, Ps, e_index), None
            elif sys is None or not same or k == early:
                sys, split = fam.at(K), None
            if mom is None:
                mom = _first_moments(sys, x0)
            if split is None and isinstance(mom, Moments):
                split = Split.of(sys, mom.a, mom.b)
                if split is None:  # a state met a mode: every state per mode from here
                    mom = (*mom.per_mode(), mom.pi)
            built[key] = (sys, split)
            tot = mom.second() if split else mom[0].sum(axis=0)
            for i, sl in zip(c, sys.e_index.values(), strict=True):  # by position
                ms[i - 1] = float(np.trace(tot[sl, sl]))
            if split:
                mom = mom.step(split)
            else:
                pi_next = sys.carry(mom[2])
                mom = (*sys.step(mom[0], mom[1], pi_next), pi_next)
            st[1], st[2], st[5] = sys, mom, split
        value = float(ms.mean())
        if floor is None:
            out.append(value)
        else:
            if not np.isfinite(value):
                return None
            if abs(value - floor) > SETTLE_FRACTION * floor:
                last_out = k + 1
            elif abs(value - floor) <= SETTLE_FRACTION * floor / 10 and k > last_out + 10:
                return last_out
        if measure:
            I_KH = np.eye(dyn.n) - K @ Cb
            P = I_KH @ P @ I_KH.T + K @ R @ K.T
        P = A @ P @ A.T + Q
        K_last = K
    return np.array(out) if floor is None else None
