"""The leader frame for the per-agent loop: every agent's numbers relative to the leader's truth.

An agent in the leader frame keeps x_i - x_0, z_i - z_0, x^_i - z_0 and u_i - u_0 (u_0 from
step 0 on, zero before, as (1) has it). For these linear agents that is exact: (9) uses only
differences, the innovation of (6) and the predictor (7) do not see a common shift, and the
leader's own noise enters every agent as a common disturbance:

- plant (1) and filter predict (6): -w_0(k);
- innovation of (6) with y~ of (4): -C_bar sum_{p<h2} A^p w_0(k-1-p), the leader's coloured
  measurement noise;
- predictor (7)-(8): a propagated copy loses the leader's step z_0(s) - A z_0(s-1) (for "none",
  which does not propagate, z_0(s) - z_0(s-1)); "hold" propagates the sender's absolute input.
  A late packet (delay models) is relative to z_0 of its own step s and loses the shifts of
  the steps it is carried over, s+1 .. k, as a dropped one does.

:class:`LeaderFrame` computes those from a copy of the leader's reference stream
(testudo.agents.noise), so every core of one run shares them whatever order it runs in. The
batched engine (testudo.agents.batched) does the same arithmetic vectorised.
"""

from __future__ import annotations

import numpy as np

from testudo.agents.noise import noise_rng, sqrt_factor
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario


class LeaderFrame:
    """The leader's w_0(k), z_0(k) and the shifts derived from them, for Monte Carlo run `run`."""

    def __init__(self, scenario: Scenario, *, run: int = 0) -> None:
        dyn = scenario.dynamics
        self._dyn = dyn
        self._rng = noise_rng(scenario.run.seed, run, 0)  # the leader's own stream, copied
        self._Fq = sqrt_factor(dyn.Q)
        tf = DelayFreeTransform(dyn)
        self.C_bar = tf.C_bar
        self._drive = tf.B_bar @ np.array(scenario.leader_input)  # B_bar u_0
        self._A = np.array(dyn.A)
        self._Ap = [np.linalg.matrix_power(self._A, p) for p in range(dyn.h2)]
        self.leader_x0 = np.array(scenario.agents[0].x0, dtype=float)
        self._w: list[np.ndarray] = []
        self._z = [self.leader_x0]  # z_0(0) = x_0(0) (5)

    def w0(self, k: int) -> np.ndarray:
        """The leader's process noise w_0(k)."""
        while len(self._w) <= k:
            self._rng.standard_normal(self._dyn.l)  # v_0 first, as AgentCore draws them
            self._w.append(self._Fq @ self._rng.standard_normal(self._dyn.n))
        return self._w[k]

    def z0(self, k: int) -> np.ndarray:
        """The leader's true delay-free state z_0(k) = A z_0(k-1) + B_bar u_0 + w_0(k-1)."""
        while len(self._z) <= k:
            j = len(self._z) - 1
            self._z.append(self._A @ self._z[j] + self._drive + self.w0(j))
        return self._z[k]

    def measurement_shift(self, k: int) -> np.ndarray:
        """C_bar sum_{p<h2} A^p w_0(k-1-p): take it off y~_i(k) - C_bar x^_i (k >= h2)."""
        omega = np.zeros(self._dyn.n)
        for p, Ap in enumerate(self._Ap):
            omega = omega + Ap @ self.w0(k - 1 - p)
        return self.C_bar @ omega

    def predictor_shift(self, mode: str):
        """The shift a copy loses when propagated to step s (a function of s, s >= 1)."""
        if mode == "none":
            return lambda s: self.z0(s) - self.z0(s - 1)
        return lambda s: self._drive + self.w0(s - 1)  # z_0(s) - A z_0(s-1)
