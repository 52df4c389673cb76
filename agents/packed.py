"""The agents of one packed process, stepped together: AgentCore's sense, act and advance for
all of them in one numpy call per product instead of one per agent, bit for bit.

A packed process (network/agent_host.py) hosts up to hundreds of agents. Each
:class:`testudo.agents.core.AgentCore` does per step a few dozen numpy calls on vectors of 2-4
numbers, so at N = 100 the Python and numpy overhead per call, not the arithmetic, was most of
an agent process's time (py-spy). :class:`PackedCores` does the same arithmetic on the stacked
agents, in the same order, through the same kernels:

- sense, eqs. (1), (4), (6):  y = C x(k-h2) + F_r e_v, y~ = y + C_bar sum_p A^p B_bar u(k-1-p),
  x^(k|k) = x^(k|k-1) + K (y~ - C_bar x^(k|k-1));
- act, eqs. (9), (3):  u_i = G_i sum_j w_ij ((x*_j - f_j) - (x^_i - f_i)) + u_0 for the
  built-in protocol (each agent's predictor (7)-(8) still takes its packets and gives its
  estimates x*_j; a controller of the user's, the detector, a neighbour never heard or lost
  go through AgentCore per agent), and the state records, z(k) = x(k) + sum_{p < h1} A^p
  B_bar u(k-1-p);
- advance, eqs. (6), (1):  x^(k+1|k) = A x^(k|k) + B_bar u(k),
  x(k+1) = A x(k) + B u(k-h1) + F_q e_w.

A matrix times each agent's vector is one `np.matmul` of the matrix with the agents' stacked
column vectors: numpy's matmul runs the very BLAS matrix-vector product (gemv) for each agent
that `A @ x` runs for one, so each result is that of the agent's own call; sums and differences
are elementwise, in the same order. Each agent keeps its own noise stream (its draws are taken
one agent at a time, as AgentCore takes them) and its own state in its AgentCore, which its
predictor and a restart read and write as before. Where the equality is not shown (a leader
frame, an output or input of dimension 1, agents whose filters differ in P or in their step)
the agents step one by one through AgentCore itself. tests/test_packed.py checks both paths
against AgentCore bit for bit.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np

from testudo.agents.core import AgentCore
from testudo.agents.protocol import PaperProtocol
from testudo.model.messages import Packet, State


class PackedCores:
    """The cores `cores` (all of one scenario, at one step) stepped together."""

    def __init__(self, cores: Sequence[AgentCore]) -> None:
        self.cores = list(cores)
        c0 = self.cores[0]
        dyn = c0.scenario.dynamics
        self._dyn = dyn
        tr = c0.transform
        self._C, self._A, self._B = dyn.C, dyn.A, dyn.B
        self._C_bar, self._AB, self._h = tr.C_bar, tr._AB, tr.h
        self._Fr, self._Fq = c0._Fr, c0._Fq
        self._obs_F, self._obs_B, self._obs_H = c0.observer._F, c0.observer._B, c0.observer._H
        # numpy's dot treats a (1, 1) operand as a scalar, not a matrix-vector product: the
        # packed products are those of the per-agent calls only from dimension 2 on
        self.packed = (
            len(self.cores) > 1
            and min(dyn.n, dyn.m, dyn.l) >= 2
            and all(c._frame is None and c.scenario is c0.scenario for c in self.cores)
        )
        # u(k) of the built-in protocol (9) at once: no detector, no controller of the user's
        self._protocol = self.packed and all(
            c.is_leader or (c.detector is None and type(c.controller) is PaperProtocol)
            for c in self.cores
        )

    def _together(self) -> bool:
        """The agents are at one step and their filters share P (after a restart they differ
        until the next covariance step makes them the same shared array again)."""
        c0 = self.cores[0]
        P, k = c0.observer._P, c0.step
        return self.packed and all(c.observer._P is P and c.step == k for c in self.cores)

    def sense(self) -> list[Packet]:
        """AgentCore.sense of every core, in order: their packets."""
        if not self._together():
            return [c.sense() for c in self.cores]
        cores, dyn = self.cores, self._dyn
        k = cores[0].step
        noise = np.stack([c._rng.standard_normal(dyn.l) for c in cores])
        V = np.matmul(self._Fr, noise[:, :, None])[:, :, 0]
        X = np.stack([c.observer._x for c in cores])  # (N, n, 1): x^(k|k-1)
        if k >= dyn.h2:
            Xd = np.stack([c._x_hist[-1] for c in cores])
            Y = np.matmul(self._C, Xd[:, :, None])[:, :, 0] + V
            total = np.zeros((len(cores), self._AB[0].shape[0]))
            for p in range(min(self._h, len(cores[0]._u_hist))):
                Up = np.stack([c._u_hist[p] for c in cores])
                total = total + np.matmul(self._AB[p], Up[:, :, None])[:, :, 0]
            Yt = Y + np.matmul(self._C_bar, total[:, :, None])[:, :, 0]
            ob = cores[0].observer
            K, P = ob._cov.update(ob._P)
            H = self._obs_H
            X = X + np.matmul(K, Yt[:, :, None] - np.matmul(H, X))
            for i, c in enumerate(cores):
                c.observer._K, c.observer._P, c.observer._x = K, P, X[i]
        xs = X[:, :, 0].tolist()
        return [Packet(k, c.id, xs[i], c._u_hist[0].tolist()) for i, c in enumerate(cores)]

    def act(self, inputs: Sequence[tuple[Sequence[Packet], Collection[int]] | None]) -> list[State]:
        """AgentCore.act of every core, in order (`inputs`: each core's delivered packets and
        lost senders, None for a core without an inbox): u(k) by (9) agent by agent
        (AgentCore.decide: the predictor, the controller), then the state records together,
        z(k) by (3): x(k) + sum_{p < h1} A^p B_bar u(k-1-p)."""
        cores = self.cores
        if self._protocol and self._together():
            verdicts = self._decide_together(inputs)
        else:
            verdicts = [c.decide() if got is None else c.decide(*got)
                        for c, got in zip(cores, inputs, strict=True)]  # fmt: skip
        if not self._together():
            return [c.record(v) for c, v in zip(cores, verdicts, strict=True)]
        k = cores[0].step
        X = np.stack([c.x for c in cores])
        total = np.zeros(X.shape)
        for p in range(min(self._dyn.h1, len(cores[0]._u_hist))):
            Up = np.stack([c._u_hist[p] for c in cores])
            total = total + np.matmul(self._AB[p], Up[:, :, None])[:, :, 0]
        Z = X + total
        xs, zs = X.tolist(), Z.tolist()
        xh = np.stack([c.observer._x for c in cores])[:, :, 0].tolist()
        us = np.stack([c._u for c in cores]).tolist()
        return [State(k, c.id, xs[i], zs[i], xh[i], us[i], verdicts[i])
                for i, c in enumerate(cores)]  # fmt: skip

    def _decide_together(self, inputs) -> list[list]:
        """AgentCore.decide of every core, the built-in protocol (9) of the followers that
        hear from every in-neighbour (none lost) at once: per agent the packets go into its
        predictor (AgentCore.take) and its estimates are read; then, as consensus_input does,
        drive = 0, drive = drive + w_j ((x*_j - f_j) - (x^_i - f_i)) for each j in order,
        u_i = G_i drive + u_0. The others (a neighbour never heard or lost, another number of
        neighbours) go through AgentCore.control; all of them if some u is not finite (its
        check and message are checked_control's)."""
        k = self.cores[0].step
        together, fresh, rows = [], [], []
        for c, got in zip(self.cores, inputs, strict=True):
            if got is None or c.is_leader:
                c.decide()
                continue
            delivered, lost = got
            heard = c.take(delivered, [])
            ests = [] if lost else [c.predictor.estimate(j, k) for j, _ in c.neighbours]
            if (
                lost
                or not ests
                or any(e is None for e in ests)
                or (rows and len(ests) != len(rows[0]))
            ):
                c.control(heard, lost)
                continue
            together.append(c)
            fresh.append(heard)
            rows.append(ests)
        if together:
            U = self._protocol_inputs(together, rows)
            if np.isfinite(U).all():
                for i, c in enumerate(together):
                    c._u = U[i]
            else:
                for c, heard in zip(together, fresh, strict=True):
                    c.control(heard)
        return [[] for _ in self.cores]

    def _protocol_inputs(self, cores: list[AgentCore], rows: list[list[np.ndarray]]):
        XH = np.stack([c.observer._x[:, 0] for c in cores])
        me = XH - np.stack([c._offset for c in cores])
        drive = np.zeros_like(me)
        for j in range(len(rows[0])):
            est = np.stack([r[j] for r in rows])
            off = np.stack([c._offsets[c.neighbours[j][0]] for c in cores])
            w = np.array([c.neighbours[j][1] for c in cores], dtype=float)[:, None]
            drive = drive + w * ((est - off) - me)
        G = np.stack([c._gain for c in cores])
        return np.matmul(G, drive[:, :, None])[:, :, 0] + cores[0]._u0

    def advance(self) -> None:
        """AgentCore.advance of every core, in order."""
        if not self._together():
            for c in self.cores:
                c.advance()
            return
        cores, dyn = self.cores, self._dyn
        noise = np.stack([c._rng.standard_normal(dyn.n) for c in cores])
        W = np.matmul(self._Fq, noise[:, :, None])[:, :, 0]
        U = np.stack([c._u for c in cores])
        ob = cores[0].observer
        X = np.stack([c.observer._x for c in cores])
        Xp = np.matmul(self._obs_F, X) + np.matmul(self._obs_B, U[:, :, None])
        P = ob._cov.predict(ob._P)
        applied = U if dyn.h1 == 0 else np.stack([c._u_hist[dyn.h1 - 1] for c in cores])
        Xs = np.stack([c.x for c in cores])
        Xn = (
            np.matmul(self._A, Xs[:, :, None])[:, :, 0]
            + np.matmul(self._B, applied[:, :, None])[:, :, 0]
        )
        Xn = Xn + W
        for i, c in enumerate(cores):
            c.observer._x, c.observer._P = Xp[i], P
            c._u_hist.appendleft(c._u)
            c._x_hist.appendleft(Xn[i])
            c.step += 1
