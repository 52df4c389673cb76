"""How good the paper's observer really is: the honest gap to the optimal estimator.

The transformed measurement (4)-(5) is

    y~(k) = C_bar z(k) + v(k) - C_bar sum_{p=0}^{h2-1} A^p w(k-1-p),

so its noise is coloured and correlated with the process noise whenever h2 > 0. The paper's
filter (6) treats it as white with covariance R. Stacking the noise the measurement still
remembers into xi(k) = [z(k); w(k-1); ...; w(k-h2)] gives an exact white-noise model

    xi(k+1) = F xi(k) + G w(k),   y~(k) = H xi(k) + v(k),

with H = [C_bar, -C_bar, -C_bar A, ..., -C_bar A^(h2-1)]. On it

- the paper's filter is the fixed-gain estimator [x^; 0] with gain [K; 0], whose true
  steady-state error covariance solves a discrete Lyapunov equation;
- the optimal (Kalman) estimator of xi comes from the Riccati equation of (F, H, G Q G^T, R).

Both are compared on the z block: mean-square error E||z(k) - x^(k|k)||^2 in steady state.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sl

from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Dynamics


@dataclasses.dataclass(frozen=True)
class EstimationGap:
    """Steady-state E||z - x^(k|k)||^2: as the filter believes, as it is, and at best."""

    believed: float  # trace of the filter's own P(k|k): what (6) thinks its error is
    actual: float  # the paper's filter under the true, coloured measurement noise
    optimal: float  # the Kalman filter of the augmented model: the best any estimator does

    @property
    def excess(self) -> float:
        """How much worse than optimal the paper's filter is, as a fraction (0 = optimal)."""
        return self.actual / self.optimal - 1.0 if self.optimal > 0 else 0.0

    def to_json(self) -> dict[str, float]:
        """The gap as JSON (`testudo check --json`'s estimation keys)."""
        return {
            "mse_believed": self.believed,
            "mse_actual": self.actual,
            "mse_optimal": self.optimal,
            "excess_over_optimal": self.excess,
        }


def _augmented(dyn: Dynamics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tr = DelayFreeTransform(dyn)
    n, h2, A = dyn.n, dyn.h2, np.asarray(dyn.A)
    size = n * (1 + h2)
    F = np.zeros((size, size))
    F[:n, :n] = A
    G = np.zeros((size, n))
    G[:n] = np.eye(n)
    if h2:
        G[n : 2 * n] = np.eye(n)  # the slot w(k-1) of xi(k+1) holds w(k)
        for p in range(1, h2):  # shift the remembered noise one slot down
            F[n * (p + 1) : n * (p + 2), n * p : n * (p + 1)] = np.eye(n)
    H = np.hstack([tr.C_bar] + [-tr.C_bar @ np.linalg.matrix_power(A, p) for p in range(h2)])
    return F, G, H


def _filtered(P_pred: np.ndarray, H: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S = H @ P_pred @ H.T + R
    K = np.linalg.solve(S, H @ P_pred).T  # P H^T S^-1 (S symmetric)
    return P_pred - K @ H @ P_pred, K


def estimation_gap(dyn: Dynamics) -> EstimationGap:
    """The three steady-state errors of the observer (6) for one model."""
    tr = DelayFreeTransform(dyn)
    A, Q, R, n = np.asarray(dyn.A), np.asarray(dyn.Q), np.asarray(dyn.R), dyn.n
    # The paper's filter: its own Riccati solution (predicted covariance) and gain.
    P = sl.solve_discrete_are(A.T, tr.C_bar.T, Q, R)
    P_post, K = _filtered(P, tr.C_bar, R)
    F, G, H = _augmented(dyn)
    Ka = np.zeros((F.shape[0], K.shape[1]))
    Ka[:n] = K
    I_KH = np.eye(F.shape[0]) - Ka @ H
    # Fixed-gain error: e_pred(k+1) = F (I - Ka H) e_pred(k) - F Ka v(k) + G w(k).
    M = F @ I_KH
    W = F @ Ka @ R @ Ka.T @ F.T + G @ Q @ G.T
    Sigma_pred = sl.solve_discrete_lyapunov(M, W)
    Sigma_post = I_KH @ Sigma_pred @ I_KH.T + Ka @ R @ Ka.T
    # The optimal estimator of the augmented model.
    Pa = sl.solve_discrete_are(F.T, H.T, G @ Q @ G.T, R)
    Pa_post, _ = _filtered(Pa, H, R)
    return EstimationGap(
        believed=float(np.trace(P_post)),
        actual=float(np.trace(Sigma_post[:n, :n])),
        optimal=float(np.trace(Pa_post[:n, :n])),
    )


def innovation_covariances(dyn: Dynamics) -> tuple[np.ndarray, np.ndarray]:
    """(S as the filter (6) believes it, S as it is) in steady state: the innovation
    y~(k) - C_bar x^(k|k-1) has covariance H Sigma_pred H^T + R under the coloured noise."""
    tr = DelayFreeTransform(dyn)
    A, Q, R, n = np.asarray(dyn.A), np.asarray(dyn.Q), np.asarray(dyn.R), dyn.n
    P = sl.solve_discrete_are(A.T, tr.C_bar.T, Q, R)
    _, K = _filtered(P, tr.C_bar, R)
    F, G, H = _augmented(dyn)
    Ka = np.zeros((F.shape[0], K.shape[1]))
    Ka[:n] = K
    M = F @ (np.eye(F.shape[0]) - Ka @ H)
    Sigma_pred = sl.solve_discrete_lyapunov(M, F @ Ka @ R @ Ka.T @ F.T + G @ Q @ G.T)
    return tr.C_bar @ P @ tr.C_bar.T + R, H @ Sigma_pred @ H.T + R
