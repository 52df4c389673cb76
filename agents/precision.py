"""The float64 precision horizon: after which step absolute coordinates have lost the floor.

With an unstable A (the paper's |eig(A)| = 1.118) the leader's state grows as rho(A)^k, and so
does every follower's, which tracks it. The consensus error e_i = z_i - z_0 - f_i (Definition
1) is a difference of such numbers: in float64 each of them carries a rounding of about
eps |x(k)|, eps = 2.2e-16, and the differences in (9), the filter's innovations (6) and the
metric inherit it. The horizon K is the first step at which

    eps * |x_0(k)|  >  1 % of sqrt(floor),

|x_0(k)| the RMS size of the leader's state, x_0(k+1) = A x_0(k) + B u_0(k - h1) + w_0(k) from
its x0 (mean and covariance propagated: its noise excites the unstable modes too) and floor the
stationary E||z_i - z_0 - f_i||^2. Past K, a run in absolute coordinates measures rounding, not
the loop; the leader frame (`--frame leader`, testudo.agents.batched) has no such limit. K is
None when rho(A) <= 1. At K itself a run's mean-square error is off by some 10-20 % (the
rounding passes through the loop); 1e-9 relative agreement holds while the rounding stays
below about 1e-11 of the RMS floor (tests/test_precision.py).

The floor: without attacks, the stationary floor of the closed loop in leader-frame
coordinates with the steady-state Kalman gain, a linear system s(k+1) = F s(k) + G n(k) in
(z_i - z_0, x^_i(k|k-1) - z_0, the w_i(k-1..k-h2) of the coloured measurement noise (4))
driven by n = (v_i, w_i); its covariance solves the Lyapunov equation P = F P F^T + G Sigma G^T
(exact). Under attack the loop is a Markov jump linear system, and the attack may lower the
floor as well as raise it (the attack-aware gains of paper-example-1-robust: 12.9 without
attack, 7.5 with it). Its stationary second moment is exact where the attack is a stationary
Markov chain (agents/exact_floor.py); elsewhere the attacked floor is measured: a short seeded
Monte Carlo in the leader frame. When the loop does not settle, or the fleet is too large
(MAX_MODEL states, MEASURE_AGENTS agents), the floor falls back to the lower bound
2 tr(Q) (w_i(k) - w_0(k) enters e_i(k+1) after every decision of step k is made), which makes
K early, never late. A factor 10 on the floor moves K by log(sqrt(10)) / log(rho(A)) steps
(10 for the paper's A).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from testudo.agents.batched import simulate_batch
from testudo.agents.exact_floor import ExactFloor, exact_floor
from testudo.agents.measures import growing
from testudo.agents.theory import spectral_radius, steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario

EPS = float(np.finfo(float).eps)
FRACTION = 0.01  # rounding above this share of the RMS floor: precision lost
MAX_MODEL = 400  # states of the Lyapunov model beyond which the 2 tr(Q) bound is used
MAX_STEPS = 100_000  # the search for K stops here (None with a note beyond)
MEASURE_RUNS, MEASURE_STEPS, MEASURE_AGENTS = 16, 300, 64  # the attacked floor's Monte Carlo


@dataclasses.dataclass(frozen=True)
class PrecisionHorizon:
    """The float64 horizon of one scenario in absolute coordinates.

    Attributes:
        step: K, the first step whose rounding exceeds FRACTION of the RMS floor; None when
            rho(A) <= 1 (or beyond MAX_STEPS, see `note`).
        floor: the floor the threshold refers to (E||e||^2); None when A is stable (not
            needed, not computed).
        floor_model: "lyapunov" (the attack-free loop, exact without attacks), "exact" (the
            attacked loop's stationary second moment), "monte carlo" or "2 tr(Q): a lower
            bound".
        rho_A: spectral radius of A.
        note: one sentence on how the floor was obtained.
    """

    step: int | None
    floor: float | None
    floor_model: str
    rho_A: float  # noqa: N815 - named after the maths
    note: str

    def to_json(self) -> dict[str, Any]:
        """The horizon as JSON (`testudo check --json`'s precision keys)."""
        return dataclasses.asdict(self)


def leader_scale(scenario: Scenario, steps: int) -> np.ndarray:
    """[k] RMS size sqrt(|E x_0(k)|^2 + tr Cov x_0(k)) of the leader's state, k = 0..steps-1."""
    dyn = scenario.dynamics
    A, B, Q = np.array(dyn.A), np.array(dyn.B), np.array(dyn.Q)
    u0 = np.array(scenario.leader_input)
    mean, cov = np.array(scenario.agents[0].x0, dtype=float), np.zeros((dyn.n, dyn.n))
    out = np.full(steps, np.inf)
    for k in range(steps):
        if not np.isfinite(out[k - 1]) and k > 0:
            break
        out[k] = np.sqrt(mean @ mean + np.trace(cov))
        applied = u0 if k >= dyn.h1 else np.zeros_like(u0)  # u(k-h1) = 0 before k = h1 (1)
        mean = A @ mean + B @ applied
        cov = A @ cov @ A.T + Q
    return out


def attack_free_floor(scenario: Scenario) -> float | None:
    """Stationary mean over followers of E||z_i - z_0||^2 without attacks (offsets aside).

    None when the model is larger than MAX_MODEL states or the loop is not stable.
    """
    dyn = scenario.dynamics
    n, l, h2, N = dyn.n, dyn.l, dyn.h2, scenario.n_followers
    size = N * n + (N + 1) * n * (1 + h2)
    if N == 0 or size > MAX_MODEL:
        return None
    A, Q, R = np.array(dyn.A), np.array(dyn.Q), np.array(dyn.R)
    tf = DelayFreeTransform(dyn)
    Bb, Cb = tf.B_bar, tf.C_bar
    try:
        K, _ = steady_state_kalman(A, Cb, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    Ap = [np.linalg.matrix_power(A, p) for p in range(h2)]
    gains = [np.array(a.gain) for a in scenario.agents[1:]]
    nbrs = [scenario.in_neighbours(i) for i in range(1, N + 1)]

    def mm(M: np.ndarray, X: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ajb->aib", M, X)

    def step(s: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """One step of the model for a batch of state columns s [S, b] and noises [V, b]."""
        b = s.shape[1]
        zf = np.concatenate([np.zeros((1, n, b)), s[: N * n].reshape(N, n, b)])  # z'_0 = 0
        xp = s[N * n : N * n + (N + 1) * n].reshape(N + 1, n, b)
        hist = s[N * n + (N + 1) * n :].reshape(N + 1, h2, n, b)  # w(k-1), ..., w(k-h2)
        v = noise[: (N + 1) * l].reshape(N + 1, l, b)
        w = noise[(N + 1) * l :].reshape(N + 1, n, b)
        omega = sum((mm(Ap[p], hist[:, p]) for p in range(h2)), np.zeros_like(xp))
        post = xp + mm(K, mm(Cb, zf - omega - xp) + v)  # (4), (6): x^(k|k)
        u = np.zeros((N + 1, Bb.shape[1], b))
        for i in range(1, N + 1):  # (9) in the leader frame: u_0 cancels, offsets aside
            drive = sum(wt * (post[j] - post[i]) for j, wt in nbrs[i - 1])
            u[i] = gains[i - 1] @ drive
        bu = mm(Bb, u)
        z_next = mm(A, zf) + bu + w - w[:1]  # (5); the leader's own w_0 is common to all
        xp_next = mm(A, post) + bu - w[:1]
        # shift w(k) in, w(k-h2) out; with h2 = 0 nothing is remembered (hist[:, :-1] would
        # keep a slot and leave F non-square)
        hist_next = np.concatenate([w[:, None], hist], axis=1)[:, :h2]
        parts = (z_next[1:], xp_next, hist_next)
        return np.concatenate([p.reshape(-1, b) for p in parts])

    V = (N + 1) * (l + n)
    F = step(np.eye(size), np.zeros((V, size)))
    G = step(np.zeros((size, V)), np.eye(V))
    if spectral_radius(F) >= 1:
        return None
    # SciPy only for an unstable A: the launcher computes K before every run
    import scipy.linalg

    sigma = scipy.linalg.block_diag(*([R] * (N + 1) + [Q] * (N + 1)))
    P = scipy.linalg.solve_discrete_lyapunov(F, G @ sigma @ G.T)
    return float(np.trace(P[: N * n, : N * n]) / N)


def measured_floor(scenario: Scenario) -> float | None:
    """The attacked floor by a short seeded Monte Carlo in the leader frame (no horizon there).

    MEASURE_RUNS runs of MEASURE_STEPS steps, the mean of the second half; None when the
    fleet is too large for a quick measurement or the runs do not settle.
    """
    if len(scenario.agents) > MEASURE_AGENTS:
        return None
    # the DoS floor: deception attacks are outside the batched engine (and of this estimate)
    sc = scenario.dos_only().with_overrides(steps=MEASURE_STEPS)
    with np.errstate(over="ignore", invalid="ignore"):
        ms = simulate_batch(sc, MEASURE_RUNS, draws="fast", frame="leader").ms.mean(axis=0)
    half = ms[MEASURE_STEPS // 2 :]
    if not np.all(np.isfinite(ms)) or growing(half):
        return None
    return float(half.mean())


def precision_horizon(
    scenario: Scenario,
    *,
    fraction: float = FRACTION,
    floor: float | None = None,
    exact: ExactFloor | None = None,
) -> PrecisionHorizon:
    """K for `scenario`: the first step with EPS |x_0(k)| > fraction sqrt(floor).

    `floor`: use this floor instead of the model's (e.g. the 2 tr(Q) bound, for a cheap early
    estimate of K). `exact`: this scenario's exact_floor, already solved (`check` shares it).
    """
    dyn, att = scenario.dynamics, scenario.attack
    rho = spectral_radius(np.array(dyn.A))
    if rho <= 1:
        return PrecisionHorizon(None, None, "none", rho, "A is stable: no horizon")
    attacked = att.probability > 0 or bool(
        att.windows or att.periodic or att.schedule or att.models
    )
    if floor is None and attacked and exact is None:
        exact = exact_floor(scenario, settle=False)
    if floor is not None:
        model, note = "given", "the floor given by the caller"
    elif attacked and exact.method == "exact":
        floor, model = exact.floor, "exact"
        note = "stationary floor of the attacked loop (Markov jump linear system)"
    elif attacked:
        floor, model = measured_floor(scenario), "monte carlo"
        note = f"attacked floor measured in the leader frame ({MEASURE_RUNS} x {MEASURE_STEPS})"
    else:
        floor, model = attack_free_floor(scenario), "lyapunov"
        note = "stationary floor of the attack-free loop (Lyapunov)"
    if floor is None or floor <= 0:
        floor = 2 * float(np.trace(np.array(dyn.Q)))
        model = "2 tr(Q): a lower bound"
        note = (
            "no stationary floor (the loop does not settle) or the model is too large: "
            "2 tr(Q) bounds the floor below, so K errs early"
        )
    if floor <= 0:
        return PrecisionHorizon(None, floor, model, rho, note + "; zero noise: no floor")
    limit = fraction * np.sqrt(floor) / EPS
    k, chunk = 0, 1024
    with np.errstate(over="ignore", invalid="ignore"):
        while k < MAX_STEPS:
            over = np.flatnonzero(leader_scale(scenario, k + chunk)[k:] > limit)
            if over.size:
                return PrecisionHorizon(k + int(over[0]), floor, model, rho, note)
            k, chunk = k + chunk, chunk * 2
    return PrecisionHorizon(None, floor, model, rho, note + f"; beyond {MAX_STEPS} steps")


@dataclasses.dataclass(frozen=True)
class FloorSummary:
    """The noise floor under the scenario's attack, exact beside measured (`testudo check`).

    Its fields are `check --json`'s keys of the same names.

    Attributes:
        floor_exact: the stationary E||z_i - z_0 - f_i||^2 averaged over followers (None where
            the exact method does not apply or the floor does not exist).
        floor_exact_per_follower: the same per follower, ids 1..N (None: no exact floor).
        floor_exact_settle_step: the first step from which the transient stays within 1 % of
            the floor (None: not computed or never).
        floor_exact_ms_growth: the noise-free loop's per-step growth of E||x||^2, the worst
            closure's (None: not computed).
        floor_exact_reason: one sentence on what the exact method did, or why not.
        floor_method: "exact", or the Monte Carlo that measures the floor instead.
        floor_measured: that short leader-frame Monte Carlo's floor (None for large fleets or
            loops that do not settle).
    """

    floor_exact: float | None
    floor_exact_per_follower: tuple[float, ...] | None
    floor_exact_settle_step: int | None
    floor_exact_ms_growth: float | None
    floor_exact_reason: str
    floor_method: str
    floor_measured: float | None

    def to_json(self) -> dict[str, float | int | str | list[float] | None]:
        """The summary as plain JSON values, keys in field order (the per-follower list)."""
        out = dataclasses.asdict(self)
        if self.floor_exact_per_follower is not None:
            out["floor_exact_per_follower"] = list(self.floor_exact_per_follower)
        return out


def floor_summary(scenario: Scenario, *, exact: ExactFloor | None = None) -> FloorSummary:
    """The noise floor under the scenario's attack, exact beside measured, for `check`.

    Args:
        scenario: the scenario checked.
        exact: this scenario's exact_floor with its settle step, already solved (None: solve
            it here).
    """
    exact = exact or exact_floor(scenario)
    measured = measured_floor(scenario)
    method = (
        "exact"
        if exact.method == "exact"
        else f"monte carlo (leader frame, {MEASURE_RUNS} runs x {MEASURE_STEPS} steps, second half)"
    )
    return FloorSummary(
        floor_exact=exact.floor,
        floor_exact_per_follower=tuple(exact.per_follower) if exact.exists else None,
        floor_exact_settle_step=exact.settle_step,
        floor_exact_ms_growth=exact.ms_growth,
        floor_exact_reason=exact.reason,
        floor_method=method,
        floor_measured=measured,
    )
