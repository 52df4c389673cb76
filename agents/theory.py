"""Theorem 1 of the paper: the two Schur conditions for mean-square consensus under DoS.

With the delay-free model (5), z_i(k+1) = A z_i(k) + B_bar u_i(k) + w_i(k), and the protocol (9),
the consensus errors e_i = z_i - z_0 of the followers evolve (noise and estimation error aside) as
e(k+1) = A_x e(k) with

    A_x = A_d - B_a - B_b + B_c,      A_d = diag{A, ..., A},
    B_a = diag{g_i B_bar G_i},  g_i = sum_j a_ij,     B_b = diag{b_i B_bar G_i},
    B_c = [a_ij B_bar G_i]_ij,

i.e. block (i, i) is A - (g_i + b_i) B_bar G_i and block (i, j) is a_ij B_bar G_i. Theorem 1 asks
that A_x and A - K C_bar A be Schur, K the steady-state Kalman gain of (A, C_bar, Q, R):

    P = A P A^T - A P C_bar^T (C_bar P C_bar^T + R)^-1 C_bar P A^T + Q    (P = P(k|k-1))
    K = P C_bar^T (C_bar P C_bar^T + R)^-1,

which makes the filter error e(k+1) = (A - K C_bar A) e(k) + noise, eq. (11).
The DoS process (alpha, d) enters through its effective rate (a Markov chain on the run length).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from testudo.agents.dos import effective_attack_rate
from testudo.agents.noise import Stream, stream
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario

# A spectral radius this close to 1 is not called Schur: it is below 1 only by rounding.
SCHUR_MARGIN = 1e-9


def spectral_radius(M: np.ndarray) -> float:
    """The largest |eigenvalue| of M (0 for an empty matrix).

    Args:
        M: [n, n] a square matrix.
    """
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def interaction_matrix(scenario: Scenario) -> np.ndarray:
    """L + diag(b): the follower Laplacian (row i: g_i on the diagonal, -a_ij off it) plus b_i."""
    a = scenario.adjacency
    return np.diag(a.sum(axis=1)) - a + np.diag(scenario.leader_weights)


def closed_loop_matrix(
    A: np.ndarray, B_bar: np.ndarray, gains: list[np.ndarray], adjacency: np.ndarray, b: np.ndarray
) -> np.ndarray:
    """A_x of Theorem 1 from its blocks (per-follower gains G_i)."""
    N, n = len(gains), A.shape[0]
    g = adjacency.sum(axis=1)
    Ax = np.zeros((N * n, N * n))
    for i in range(N):
        BG = B_bar @ gains[i]
        for j in range(N):
            block = adjacency[i, j] * BG
            if i == j:
                block = block + A - (g[i] + b[i]) * BG
            Ax[i * n : (i + 1) * n, j * n : (j + 1) * n] = block
    return Ax


def steady_state_kalman(
    A: np.ndarray, C_bar: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(K, P) of the steady-state filter on (A, C_bar, Q, R); P is the predicted covariance."""
    P = _riccati_doubling(A, C_bar, Q, R)
    if P is None:
        # SciPy only here: importing scipy.linalg costs ~0.45 s (the launcher's start-up), and
        # its solver's triangular solves are threaded: on the shared 2 cores 2x2 took 1.4 ms
        # in the median on one thread and 15 ms threaded (load 8); the doubling 0.3 ms
        import scipy.linalg

        P = scipy.linalg.solve_discrete_are(A.T, C_bar.T, Q, R)
    K = P @ C_bar.T @ np.linalg.inv(C_bar @ P @ C_bar.T + R)
    return K, P


def _riccati_doubling(A, C, Q, R, *, iterations: int = 64) -> np.ndarray | None:
    """P of the filter's Riccati equation above by the structure-preserving doubling algorithm
    (Chu, Fan & Lin 2005, on the dual (A^T, C^T)): A_k, G_k, H_k with H_k -> P quadratically.
    None where it does not settle or P fails the equation (then the QZ solver decides)."""
    n = A.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):  # an undetectable mode: H diverges
        try:
            Ak, G, H = A.T.astype(float), C.T @ np.linalg.solve(R, C), np.array(Q, dtype=float)
            for _ in range(iterations):
                W = np.linalg.solve(np.eye(n) + G @ H, np.hstack([Ak, G @ Ak.T]))
                H_next = H + Ak.T @ H @ W[:, :n]
                Ak, G = Ak @ W[:, :n], G + Ak @ W[:, n:]
                done = np.abs(H_next - H).max() <= 1e-15 * np.abs(H_next).max()
                H = H_next
                if done or not np.all(np.isfinite(H)):
                    break
            if not np.all(np.isfinite(H)):
                return None
            P = (H + H.T) / 2
            APC = A @ P @ C.T
            res = A @ P @ A.T - APC @ np.linalg.solve(C @ P @ C.T + R, APC.T) + Q - P
        except np.linalg.LinAlgError:
            return None
    ok = np.abs(res).max() <= 1e-12 * max(np.abs(P).max(), 1e-300)
    return P if ok and np.all(np.linalg.eigvalsh(P) >= 0) else None


@dataclasses.dataclass(frozen=True, eq=False)
class TheoremCheck:
    """Everything `testudo check` reports for one scenario."""

    scenario: str
    B_bar: np.ndarray
    C_bar: np.ndarray
    A_x: np.ndarray
    rho_closed_loop: float
    worst_follower: int  # follower whose diagonal block A - (g_i+b_i) B_bar G_i is least stable
    rho_worst_block: float
    dominant_follower: int  # follower carrying the largest share of A_x's slowest mode
    K: np.ndarray | None
    P: np.ndarray | None
    rho_observer: float
    eig_interaction: np.ndarray  # eigenvalues of L + diag(b)
    abs_eig_A: np.ndarray  # noqa: N815 - named after the maths
    attack_rate_nominal: float
    attack_rate_effective: float
    max_burst: int
    failures: tuple[str, ...]

    @property
    def schur(self) -> bool:
        """Whether every closed-loop matrix of Theorem 1 is Schur stable."""
        return not self.failures

    def to_json(self) -> dict[str, Any]:
        """The check as JSON (`testudo check --json`): eigenvalues as [re, im] pairs."""

        def c(z: complex) -> list[float]:
            return [float(np.real(z)), float(np.imag(z))]

        return {
            "scenario": self.scenario,
            "B_bar": self.B_bar.tolist(),
            "C_bar": self.C_bar.tolist(),
            "rho_closed_loop": self.rho_closed_loop,
            "rho_observer": self.rho_observer,
            "schur": self.schur,
            "closed_loop_schur": self.rho_closed_loop < 1 - SCHUR_MARGIN,
            "observer_schur": self.rho_observer < 1 - SCHUR_MARGIN,
            "worst_follower": self.worst_follower,
            "rho_worst_block": self.rho_worst_block,
            "dominant_follower": self.dominant_follower,
            "kalman_gain": None if self.K is None else self.K.tolist(),
            "eig_interaction": [c(z) for z in self.eig_interaction],
            "abs_eig_A": [float(v) for v in self.abs_eig_A],
            "attack_rate_nominal": self.attack_rate_nominal,
            "attack_rate_effective": self.attack_rate_effective,
            "max_burst": self.max_burst,
            "failures": list(self.failures),
        }


def check_theorem1(scenario: Scenario) -> TheoremCheck:
    """Theorem 1's two conditions for `scenario`, with an account of what fails and by how much."""
    dyn = scenario.dynamics
    tf = DelayFreeTransform(dyn)
    A, B_bar, C_bar = np.array(dyn.A), tf.B_bar, tf.C_bar
    gains = [np.array(a.gain) for a in scenario.agents[1:]]
    adj, b = scenario.adjacency, scenario.leader_weights
    Ax = closed_loop_matrix(A, B_bar, gains, adj, b)
    rho_x = spectral_radius(Ax)
    g = adj.sum(axis=1)
    block_rho = [spectral_radius(A - (g[i] + b[i]) * B_bar @ G) for i, G in enumerate(gains)]
    worst = int(np.argmax(block_rho))
    eig, vecs = np.linalg.eig(Ax)
    top_idx = int(np.argmax(np.abs(eig)))
    top = eig[top_idx]
    n = A.shape[0]
    share = np.linalg.norm(vecs[:, top_idx].reshape(-1, n), axis=1)
    dominant = int(np.argmax(share)) + 1
    failures: list[str] = []
    if rho_x >= 1 - SCHUR_MARGIN:
        mode = f"{top.real:.4g}{top.imag:+.4g}j" if abs(top.imag) > 1e-12 else f"{top.real:.4g}"
        failures.append(
            f"rho(A_x) = {rho_x:.4g} >= 1: the closed loop is not Schur (excess {rho_x - 1:.3g}); "
            f"worst mode {mode}, mostly on agent {dominant}; worst follower block: "
            f"agent {worst + 1}, rho(A - (g+b) B_bar G) = {block_rho[worst]:.4g}"
        )
    try:
        K, P = steady_state_kalman(A, C_bar, np.array(dyn.Q), np.array(dyn.R))
        rho_o = spectral_radius(A - K @ C_bar @ A)
        if rho_o >= 1 - SCHUR_MARGIN:
            failures.append(
                f"rho(A - K C_bar A) = {rho_o:.4g} >= 1: the observer error is not Schur "
                f"(excess {rho_o - 1:.3g})"
            )
    except (np.linalg.LinAlgError, ValueError) as exc:
        # No stabilising DARE solution: (A, C_bar) not detectable or (A, Q) not stabilisable.
        K = P = None
        rho_o = float("inf")
        failures.append(
            f"no steady-state Kalman gain: the Riccati equation has no solution ({exc})"
        )
    alpha, d = scenario.attack.probability, scenario.attack.max_burst
    return TheoremCheck(
        scenario=scenario.name,
        B_bar=B_bar,
        C_bar=C_bar,
        A_x=Ax,
        rho_closed_loop=rho_x,
        worst_follower=worst + 1,
        rho_worst_block=block_rho[worst],
        dominant_follower=dominant,
        K=K,
        P=P,
        rho_observer=rho_o,
        eig_interaction=np.linalg.eigvals(interaction_matrix(scenario)),
        abs_eig_A=np.sort(np.abs(np.linalg.eigvals(A)))[::-1],
        attack_rate_nominal=alpha,
        attack_rate_effective=effective_attack_rate(alpha, d) if alpha > 0 else 0.0,
        max_burst=d,
        failures=tuple(failures),
    )


def attacked_growth(
    scenario: Scenario, *, paths: int = 400, steps: int = 300, seed: int = 0
) -> float | None:
    """Per-step growth factor of the RMS consensus error under the scenario's Bernoulli DoS.

    A seeded Monte Carlo of the noise-free loop with perfect estimates, (7) and (9) in error
    coordinates e_j = z_j - z_0: an attacked receiver i uses p_ij = A p_ij(k-1) for follower j
    (the leader's prediction is exact), otherwise p_ij = e_j(k). Above 1 the loop is not mean-
    square stable under the attack although Theorem 1 may hold. Only for "predict" compensation
    and receiver-scope attacks (windows and periodic attacks are left out); None otherwise.
    """
    if scenario.compensation != "predict" or scenario.attack.scope != "receiver":
        return None
    dyn = scenario.dynamics
    A, B_bar = np.array(dyn.A), DelayFreeTransform(dyn).B_bar
    adj, b = scenario.adjacency, scenario.leader_weights
    N, n = len(b), dyn.n
    BG = np.stack([B_bar @ a.gain for a in scenario.agents[1:]])  # [i, n, n]
    targets = np.isin(np.arange(1, N + 1), scenario.attack.targets)
    alpha, d = scenario.attack.probability, scenario.attack.max_burst
    rng = stream(Stream.GROWTH, seed)
    e = rng.standard_normal((paths, N, n))
    p = np.repeat(e[:, None], N, axis=1)  # p[:, i, j]: what receiver i uses for follower j
    run = np.zeros((paths, N), dtype=int)
    log_scale, half = 0.0, 0.0
    for k in range(steps):
        hit = (rng.random((paths, N)) < alpha) & (run < d) & targets
        run = np.where(hit, run + 1, 0)
        p = np.where(hit[:, :, None, None], p @ A.T, e[:, None])
        drive = np.einsum("ij,pijn->pin", adj, p) - (adj.sum(1) + b)[None, :, None] * e
        e = e @ A.T + np.einsum("imn,pin->pim", BG, drive)
        ms = float(np.mean(np.sum(e**2, axis=(1, 2))))
        if not np.isfinite(ms) or ms == 0.0:
            return float("inf") if not np.isfinite(ms) else 0.0
        e, p = e / np.sqrt(ms), p / np.sqrt(ms)  # renormalise; the log keeps the scale
        log_scale += np.log(ms)
        if k == steps // 2 - 1:
            half = log_scale
    return float(np.exp((log_scale - half) / (steps - steps // 2) / 2))
