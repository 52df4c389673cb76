"""The exact noise floor under attack: stationary second moments of the whole attacked loop.

The loop of agents/batched.py in the leader frame, with the steady-state Kalman gain K of (6),
is a Markov jump linear system (MJLS) per upstream closure of followers (agents/closure_mjls.py
builds its state and jump matrices from (3)-(9))

    x(k+1) = M_theta(k) x(k) + c_theta(k) + G_theta(k) n(k),    n(k) = (v_a(k), w_a(k)),

theta(k) the attack pattern of step k: the attack chains that are Markov (agents/chains.py),
per receiver (scope "receiver") or per link (scope "link"), the Bernoulli run length 0..d and
the Gilbert-Elliott chains. With S_theta = E[x x^T 1{theta}] and q_theta = E[x 1{theta}]
(Costa, Fragoso & Marques, "Discrete-time Markov jump linear systems", ch. 3, Prop. 3.35, and
ch. 4 for the noise):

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

The closure's names (Unit, attack_units, closure_system, ClosureFamily, initial_state,
closures) are re-exported from agents/closure_mjls.py for code written against this module.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from testudo.agents.closure_mjls import ClosureFamily as ClosureFamily
from testudo.agents.closure_mjls import Unit as Unit
from testudo.agents.closure_mjls import attack_units as attack_units
from testudo.agents.closure_mjls import closure_layout, closure_parts, structure_key
from testudo.agents.closure_mjls import closure_system as closure_system
from testudo.agents.closure_mjls import closures as closures
from testudo.agents.closure_mjls import initial_state as initial_state
from testudo.agents.mjls import Moments, NoisyJumpSystem, Split, mode_free, stationary
from testudo.agents.theory import steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario

MAX_MODES = 1024  # joint attack modes of one closure
MAX_STATE = 96  # states of one closure's MJLS
SETTLE_FRACTION = 0.01  # settle_step: |E||e||^2 - floor| <= this share of the floor
MAX_SETTLE = 20_000
MEASURED = "measured"  # the floor is measured (agents/precision.py says by which Monte Carlo)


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
        sizes.append((modes, closure_layout(scenario, c)[3]))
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
    keys = {c: structure_key(scenario, c, units) for c in cls}
    systems: dict[tuple, NoisyJumpSystem] = {}
    for c in cls:
        if keys[c] not in systems:
            M, cc, G, sigma, P, e_index = closure_parts(scenario, c, K)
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
        _, _, L, s = closure_layout(scenario, c)
        x0 = initial_state(scenario, L, s)
        key = structure_key(scenario, c, units)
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
                M, cc, G, sigma, Ps, e_index = closure_parts(scenario, c, K, k)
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
