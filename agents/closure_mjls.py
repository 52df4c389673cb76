"""A closure of the attacked loop as a Markov jump linear system: its state and jump matrices.

The loop of agents/batched.py in the leader frame (offsets taken off: (A - I) f_i = 0), with
a Kalman gain K of (6), is a Markov jump linear system (MJLS)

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
e and xp advance by (5) and the filter's predict, both less w_0(k). The step is linear in x,
n and the constant 1, so one evaluation on the columns of the identity gives M, c and G for
every mode at once; it is affine in K (K enters once, in the update), which ClosureFamily
uses for the filter's K(k).

The modes are the attack chains that are Markov (agents/chains.py): per receiver (scope
"receiver") or per link (scope "link"), the Bernoulli run length 0..d and the Gilbert-Elliott
chains. The jump matrices are block triangular over the strongly connected groups of the
follower graph, so follower i's second moment needs only i's upstream closure (its group and
every group that reaches it) and the chains of the receivers in it (`closures`).
agents/exact_floor.py solves these systems for the stationary floor and its transient.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from testudo.agents.chains import Chain, follower_groups
from testudo.agents.mjls import NoisyJumpSystem
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class Unit:
    """One attack chain of the loop and the edges (receiver, sender) it drops when it hits."""

    chain: Chain
    edges: tuple[tuple[int, int], ...]
    run: np.ndarray  # per chain state, its Bernoulli run length (-1: not a Bernoulli state)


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


def closure_layout(scenario: Scenario, closure: Sequence[int]):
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


@dataclasses.dataclass(frozen=True, eq=False)
class _ClosureStep:
    """One step of a closure's loop at Kalman gain K, in the order of agents/batched.py, on
    columns of states: the map x(k) -> x(k+1) of the module docstring, applied to the columns
    of the identity (M), the constant (c) and the unit noises (G) of every mode at once.

    `L` is the state's layout (closure_layout), `s` its size; a noise column stacks v_a (l
    each) then w_a (n each) over `agents`, the leader first.
    """

    scenario: Scenario
    closure: tuple[int, ...]
    K: np.ndarray
    agents: list[int]
    edges: list[tuple[int, int]]
    L: dict[tuple, slice]
    s: int
    A: np.ndarray
    Bb: np.ndarray
    Cb: np.ndarray
    Ap: list[np.ndarray]  # A^p, p = 0..h2-1: omega = sum_p A^p w(k-1-p) of (4)
    weight: dict[tuple[int, int], float]
    gains: dict[int, np.ndarray]

    @classmethod
    def of(cls, scenario: Scenario, closure: Sequence[int], K: np.ndarray) -> _ClosureStep:
        """The step of `closure` (1-based follower ids) at gain K."""
        dyn = scenario.dynamics
        A = np.array(dyn.A)
        tf = DelayFreeTransform(dyn)
        agents, edges, L, s = closure_layout(scenario, closure)
        return cls(
            scenario, tuple(closure), K, agents, edges, L, s, A, tf.B_bar, tf.C_bar,
            [np.linalg.matrix_power(A, p) for p in range(dyn.h2)],
            {(i, j): w for i in closure for j, w in scenario.in_neighbours(i)},
            {a.id: np.array(a.gain) for a in scenario.agents[1:]},
        )  # fmt: skip

    @property
    def nv(self) -> int:
        """The noise's size: (v_a, w_a) per agent of the closure, leader included."""
        return len(self.agents) * (self.scenario.dynamics.l + self.scenario.dynamics.n)

    def blk(self, x: np.ndarray, key: tuple) -> np.ndarray:
        """The rows of `x` that hold the state block `key`."""
        return x[self.L[key]]

    def __call__(
        self, x: np.ndarray, noise: np.ndarray, one: np.ndarray, dropped: dict, heard: dict
    ) -> np.ndarray:
        """x(k+1) for state columns x [s, b], noise columns [nv, b], the constant `one` [b];
        per edge, [b] masks: its packet dropped, its sender heard (every mode at once)."""
        dyn, b = self.scenario.dynamics, x.shape[1]
        n, l, na = dyn.n, dyn.l, len(self.agents)
        v = {a: noise[k * l : (k + 1) * l] for k, a in enumerate(self.agents)}
        w = {a: noise[na * l + k * n : na * l + (k + 1) * n] for k, a in enumerate(self.agents)}
        out = np.zeros((self.s, b))
        err, post = self.update(x, v)
        est = self.copies(x, post, dropped, out)
        self.protocol(x, post, est, w, heard, out)
        self.predict(x, err, w, one, out)
        return out

    def update(self, x: np.ndarray, v: dict) -> tuple[dict, dict]:
        """The Kalman update (6) of every agent's filter on y~ (4): per agent its error
        z_a - x^_a(k|k) and its estimate's consensus error x^_a(k|k) - z_0 - f_a.

        x^(k|k) = xp + K (C_bar (e - omega) + v - C_bar xp), omega = sum_p A^p w(k-1-p) the
        coloured noise the filter ignores, so z - x^(k|k) = eps - K (C_bar (eps - omega) + v).
        """
        zero = np.zeros((self.scenario.dynamics.n, x.shape[1]))
        e = {0: zero, **{i: self.blk(x, ("e", i)) for i in self.closure}}
        post, err = {}, {}
        for a in self.agents:
            eps = self.blk(x, ("eps", a))
            omega = sum((P @ self.blk(x, ("hist", a, p)) for p, P in enumerate(self.Ap)), zero)
            err[a] = eps - self.K @ (self.Cb @ (eps - omega) + v[a])  # (4), (6)
            post[a] = e[a] - err[a]
        return err, post

    def copies(self, x: np.ndarray, post: dict, dropped: dict, out: np.ndarray) -> dict:
        """Each receiver's copy of its sender's x^_j, (7)-(8): the packet's x^_j(k|k) where it
        was delivered, else the old copy propagated ("predict": A x - w_0(k-1) with u^ = u_0,
        "hold": + B_bar of the last delivered input, "none": less the leader's step d_0).
        Writes the copies (and with "hold" the last delivered inputs) to `out`."""
        mode, A, Bb = self.scenario.compensation, self.A, self.Bb
        w0prev = self.blk(x, ("w0prev",))
        est = {}
        for q in self.edges:
            old = self.blk(x, ("est", q))
            if mode == "predict":
                prop = A @ old - w0prev  # (7)-(8), u^ = u_0
            elif mode == "hold":
                prop = A @ old + Bb @ self.blk(x, ("lu", q)) - w0prev
            elif ("d0",) in self.L:
                prop = old - self.blk(x, ("d0",))
            else:  # no attack reaches the closure: a copy is never stale
                prop = old
            est[q] = np.where(dropped[q], prop, post[q[1]])
            out[self.L[("est", q)]] = est[q]
            if mode == "hold":
                sent = self.blk(x, ("uprev", q[1]))
                out[self.L[("lu", q)]] = np.where(dropped[q], self.blk(x, ("lu", q)), sent)
        return est

    def protocol(
        self, x: np.ndarray, post: dict, est: dict, w: dict, heard: dict, out: np.ndarray
    ) -> None:
        """u_i by (9) in the leader frame (u_0 cancels; a sender not heard yet is left out),
        and e_i(k+1) = A e_i + B_bar u_i + w_i - w_0 by (5), written to `out`."""
        zero = np.zeros((self.scenario.dynamics.n, x.shape[1]))
        hold = self.scenario.compensation == "hold"
        for i in self.closure:
            drive = sum(
                (self.weight[q] * heard[q] * (est[q] - post[i]) for q in self.edges if q[0] == i),
                zero,
            )
            u = self.gains[i] @ drive
            out[self.L[("e", i)]] = self.A @ self.blk(x, ("e", i)) + self.Bb @ u + w[i] - w[0]
            if hold:
                out[self.L[("uprev", i)]] = u
        if hold:
            out[self.L[("uprev", 0)]] = np.zeros((self.scenario.dynamics.m, x.shape[1]))

    def predict(self, x: np.ndarray, err: dict, w: dict, one: np.ndarray, out: np.ndarray) -> None:
        """The rest of x(k+1), written to `out`: each filter's error after its predict, A (z -
        x^(k|k)) + w (5); the noise history of (4) shifted by one; w_0(k); with "none" under
        attack the leader's step d_0 = z_0(k+1) - z_0(k) = (A - I) z_0(k) + B_bar u_0 + w_0(k)
        (and z_0 itself unless A = I)."""
        A, L, h2 = self.A, self.L, self.scenario.dynamics.h2
        for a in self.agents:
            out[L[("eps", a)]] = A @ err[a] + w[a]  # (5) less the filter's predict
            if h2:
                out[L[("hist", a, 0)]] = w[a]
                for p in range(1, h2):
                    out[L[("hist", a, p)]] = self.blk(x, ("hist", a, p - 1))
        out[L[("w0prev",)]] = w[0]
        if ("d0",) in L:
            u0 = np.array(self.scenario.leader_input, dtype=float)
            drift = (self.Bb @ u0)[:, None] * one + w[0]
            z0 = self.blk(x, ("z0",)) if ("z0",) in L else None
            out[L[("d0",)]] = drift if z0 is None else (A - np.eye(len(A))) @ z0 + drift
            if z0 is not None:
                out[L[("z0",)]] = A @ z0 + drift


def _noise_covariance(scenario: Scenario, agents: int) -> np.ndarray:
    """Sigma of n(k) = (v_a(k), w_a(k)): R per agent's measurement noise of (1), then Q per
    agent's process noise, block diagonal (every agent's noise independent)."""
    dyn = scenario.dynamics
    n, l = dyn.n, dyn.l
    nv = agents * (l + n)
    sigma = np.zeros((nv, nv))
    R, Q = np.array(dyn.R), np.array(dyn.Q)
    for k in range(agents):
        sigma[k * l : (k + 1) * l, k * l : (k + 1) * l] = R
        o = agents * l + k * n
        sigma[o : o + n, o : o + n] = Q
    return sigma


def _mode_masks(
    units: Sequence[Unit], edges: Sequence[tuple[int, int]], width: int, step_k: int | None
) -> tuple[list[tuple[int, ...]], dict, dict]:
    """The joint modes theta (one chain state per unit) and, per edge, masks over `width`
    columns per mode: its packet dropped in that mode (any unit that covers it hits), and its
    sender heard (0 at an early step_k for an edge whose Bernoulli chain hit every step so far:
    run length step_k + 1, left out of (9) as the engine does)."""
    thetas = list(itertools.product(*(range(len(u.chain.hit)) for u in units)))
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
    return thetas, dropped, heard


def closure_parts(
    scenario: Scenario, closure: Sequence[int], K: np.ndarray, step_k: int | None = None
) -> tuple:
    """(M, c, G, Sigma, P, e_index) of one closure at gain K (agents/batched.py's loop): the
    jump matrices of x(k+1) = M_theta x(k) + c_theta + G_theta n(k), the noise's covariance,
    the units' transition matrices and each follower's e_i block.

    step_k: at that early step, leave out of (9) each sender not heard yet, as the engine
    does: an edge whose Bernoulli chain has hit every step so far (run length step_k + 1).
    """
    step = _ClosureStep.of(scenario, closure, K)
    s, nv = step.s, step.nv
    units = [u for u in attack_units(scenario) if any(e in step.edges for e in u.edges)]
    sigma = _noise_covariance(scenario, len(step.agents))
    # One call for every mode: per mode the columns of M, then c (the constant 1), then G (a
    # unit noise each); the modes' drops and heard senders as masks over the columns.
    width = s + 1 + nv
    thetas, dropped, heard = _mode_masks(units, step.edges, width, step_k)
    x = np.tile(np.eye(s, width), len(thetas))
    noise = np.tile(np.eye(nv, width, s + 1), len(thetas))
    one = np.tile(np.eye(1, width, s)[0], len(thetas))
    out = step(x, noise, one, dropped, heard).reshape(s, len(thetas), width).transpose(1, 0, 2)
    e_index = {i: step.L[("e", i)] for i in closure}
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
        M0, c0, G0, sigma, P, e_index = closure_parts(scenario, closure, zero)
        slopes = []
        for a, b in itertools.product(range(dyn.n), range(dyn.l)):
            E = zero.copy()
            E[a, b] = 1.0
            M1, c1, G1 = closure_parts(scenario, closure, E)[:3]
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


def structure_key(scenario: Scenario, closure: Sequence[int], units: Sequence[Unit]) -> tuple:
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
