"""A Markov jump linear system with additive noise: its moments, growth and stationary state.

x(k+1) = M_theta(k) x(k) + c_theta(k) + G_theta(k) n(k), theta a Markov chain that is the product
of independent chains (the units). With S_theta = E[x x^T 1{theta}] and q_theta = E[x 1{theta}]
(Costa, Fragoso & Marques, "Discrete-time Markov jump linear systems", ch. 3, Prop. 3.35, and
ch. 4 for the noise):

    q'_theta = M_theta t_theta + pi_theta c_theta,
    S'_theta = M_theta T_theta M_theta^T + M_theta t_theta c_theta^T + c_theta t_theta^T
               M_theta^T + pi_theta (c_theta c_theta^T + W_theta),

T_theta = sum_s P(s -> theta) S_s (and t likewise), pi the modes' distribution, W = G Sigma G^T.
Mean-square stable iff the homogeneous map's spectral radius is below 1 (ch. 3, Th. 3.9); the
stationary moments are then its one fixed point. agents/exact_floor.py builds the attacked
loop as such a system.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from testudo.agents.chains import follower_groups
from testudo.agents.theory import spectral_radius

MAX_ITER = 200_000  # fixed-point iterations of the stationary second moment


@dataclasses.dataclass(frozen=True, eq=False)
class NoisyJumpSystem:
    """One closure's MJLS: jump matrices M, affine terms c, noise covariances W = G Sigma G^T.

    Attributes:
        M: [mode, s, s]; c: [mode, s] (zero but for "none"); W: [mode, s, s].
        P: per unit, its chain's transition matrix (rows: from); modes in itertools.product
            order of the units' states.
        e_index: per follower of the closure (1-based id), the slice of its e_i.
    """

    M: np.ndarray
    c: np.ndarray
    W: np.ndarray
    P: tuple[np.ndarray, ...]
    e_index: dict[int, slice]

    @property
    def size(self) -> int:
        return self.M.shape[1]

    @functools.cached_property
    def dense(self) -> np.ndarray | None:
        """The joint chain's P^T as one matrix, when small enough to beat axis-wise sums."""
        if len(self.M) > 256:
            return None
        P = np.ones((1, 1))
        for Pk in self.P:  # itertools.product order: the first unit varies slowest
            P = np.kron(P, Pk)
        return P.T.copy()

    def carry(self, S: np.ndarray) -> np.ndarray:
        """sum_s P(s -> theta) S_s for [mode, ...] arrays (the units' chains are independent)."""
        if self.dense is not None:
            # einsum, not a BLAS product: threaded OpenBLAS took 2.7 ms for this 27 x 27 by
            # 27 x 1024 product on the shared 2 cores, einsum 0.4 ms (one thread: 0.1 / 0.3)
            return np.einsum("ts,s...->t...", self.dense, S)
        sizes = tuple(len(P) for P in self.P)
        T = S.reshape((*sizes, *S.shape[1:]))
        for axis, P in enumerate(self.P):
            T = np.moveaxis(np.tensordot(P, T, axes=([0], [axis])), 0, axis)
        return T.reshape(S.shape)

    def stationary_modes(self) -> np.ndarray:
        """pi over the joint modes: the product of each chain's stationary distribution."""
        pi = np.ones(1)
        for P in self.P:
            vals, vecs = np.linalg.eig(P.T)
            v = np.real(vecs[:, np.argmin(np.abs(vals - 1))])
            pi = np.kron(pi, v / v.sum())
        return pi

    def step(self, S, q, pi):
        """One step of the first and second moments: (S, q) of x(k) by mode of step k-1."""
        T, t = self.carry(S), self.carry(q)
        Mt = np.einsum("aij,aj->ai", self.M, t)
        S2 = self.M @ T @ np.transpose(self.M, (0, 2, 1))
        cross = Mt[:, :, None] * self.c[:, None, :]
        S2 += cross + np.transpose(cross, (0, 2, 1))
        S2 += pi[:, None, None] * (self.c[:, :, None] * self.c[:, None, :] + self.W)
        return S2, Mt + pi[:, None] * self.c

    def growth(self) -> float:
        """Spectral radius of the homogeneous second-moment map: the per-step growth of
        E||x||^2 (ch. 3, Th. 3.9). The jump matrices are block triangular over the strongly
        connected parts of their joint pattern (the filter's errors, each follower group with
        its copies, ...), and so is the map: its radius is the largest of the blocks' maps,
        each with only the chains its block depends on."""
        pattern = (np.abs(self.M) > 0).any(axis=0)
        sizes = tuple(len(P) for P in self.P)
        worst = 0.0
        for idx in follower_groups(pattern):
            sub = self.M[:, idx][:, :, idx].reshape(*sizes, len(idx), len(idx))
            keep = [ax for ax in range(len(sizes))
                    if not np.allclose(sub, sub.take([0], axis=ax), rtol=0, atol=0)]  # fmt: skip
            for ax in reversed(range(len(sizes))):
                if ax not in keep:
                    sub = sub.take(0, axis=ax)
            block = NoisyJumpSystem(
                sub.reshape(-1, len(idx), len(idx)), np.zeros(0), np.zeros(0),
                tuple(self.P[ax] for ax in keep), {},
            )  # fmt: skip
            worst = max(worst, block.block_growth())
        return worst

    def block_growth(self) -> float:
        """The radius of this system's map: a dense eigenproblem when small (ARPACK beyond;
        X -> M X M^T has eigenvalues lambda_i lambda_j, so a complex pair of M puts three of
        one modulus on top, where plain power iteration oscillates)."""
        modes, s = self.M.shape[:2]
        if modes == 1:
            return spectral_radius(self.M[0]) ** 2
        dim = modes * s * s
        if dim <= 300:
            P = np.ones((1, 1))
            for Pk in self.P:
                P = np.kron(P, Pk)
            KM = np.einsum("tai,tbj->tabij", self.M, self.M).reshape(modes, s * s, s * s)
            L = (P.T[:, :, None, None] * KM[:, None]).transpose(0, 2, 1, 3).reshape(dim, dim)
            return spectral_radius(L)
        # SciPy only here: the launcher's precision horizon loads none for a stable A
        import scipy.sparse.linalg

        op = scipy.sparse.linalg.LinearOperator(
            (dim, dim), matvec=lambda v: self._map(v.reshape(modes, s, s)).ravel(), dtype=float
        )
        # The map keeps the PSD cone: start inside it, where its Perron vector lives.
        v0 = np.broadcast_to(np.eye(s), (modes, s, s)).ravel() / modes
        vals = scipy.sparse.linalg.eigs(op, k=1, which="LM", v0=v0, tol=1e-12, ncv=24,
                                        return_eigenvectors=False)  # fmt: skip
        return float(np.abs(vals).max())

    def _map(self, S: np.ndarray) -> np.ndarray:
        return self.M @ self.carry(S) @ np.transpose(self.M, (0, 2, 1))


def stationary(sys: NoisyJumpSystem) -> np.ndarray:
    """sum_theta S_theta at the fixed point of the moments' map (mean-square stable loop)."""
    pi = sys.stationary_modes()
    modes, s = sys.M.shape[:2]
    if modes == 1:  # the Lyapunov equation S = M S M^T + N, by doubling (Smith)
        M, c = sys.M[0], sys.c[0]
        Mq = M @ np.linalg.solve(np.eye(s) - M, c)
        S = np.outer(Mq, c) + np.outer(c, Mq) + np.outer(c, c) + sys.W[0]
        for _ in range(200):
            dS = M @ S @ M.T
            S, M = S + dS, M @ M
            if np.abs(dS).max() <= 1e-18 * np.abs(S).max():
                break
        return S
    source = pi[:, None, None] * (sys.c[:, :, None] * sys.c[:, None, :] + sys.W)
    if np.any(sys.c):  # first moments: q = M carry(q) + pi c, then their cross terms
        q = _iterate(lambda q: np.einsum("aij,aj->ai", sys.M, sys.carry(q)), pi[:, None] * sys.c)
        Mt = np.einsum("aij,aj->ai", sys.M, sys.carry(q))
        cross = Mt[:, :, None] * sys.c[:, None, :]
        source = source + cross + np.transpose(cross, (0, 2, 1))
    return _iterate(sys._map, source).sum(axis=0)


def _iterate(fixed, rhs: np.ndarray) -> np.ndarray:
    """x = fixed(x) + rhs for a contraction `fixed`, iterated from rhs until what is left,
    the last change times 1 / (1 - its rate), is below 1e-9 of x. (GMRES took ten times as
    many map evaluations here: the map's spectrum crowds its radius.)"""
    x, last = rhs, None
    for k in range(MAX_ITER):
        new = fixed(x) + rhs
        delta = float(np.abs(new - x).max())
        x = new
        if last:
            rate = min(delta / last, 1 - 1e-6)
            if k > 5 and delta / (1 - rate) <= 1e-9 * float(np.abs(x).max()):
                break
        last = delta
    return x
