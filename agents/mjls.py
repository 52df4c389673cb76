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

The fixed point by blocks: the states no attack touches (the filters' errors, the noise
history) form one Lyapunov equation, and only the rest iterates over the modes, on its cross
moments with them and its own (`stationary`). On paper-example-1-robust that is 14 of 32
states, and the solve went from 58 to 20 ms (load 2-3); the iteration itself needs about 180
steps at the growth 0.868 (GMRES: 66 map evaluations, but 3x the time in its
orthogonalisation; Aitken extrapolation: a quarter fewer; Anderson: slower still).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np

from testudo.agents.chains import follower_groups
from testudo.agents.theory import spectral_radius

MAX_ITER = 200_000  # fixed-point iterations of the stationary second moment
# OpenBLAS runs a product of at most 65536 x 4 multiply-adds (m n k) on one thread. Above it
# threads it, and on the shared 2 cores 27 x 27 by 27 x 1024 took 5.8 ms threaded, einsum 0.25
# ms, column blocks below the bound 0.17 ms (27 x 196: 12 us, einsum 60-80 us).
ONE_THREAD_MNK = 65536 * 4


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
        """The state dimension of the jump system (the columns of M)."""
        return self.M.shape[1]

    @functools.cached_property
    def dense(self) -> np.ndarray | None:
        """The joint chain's P^T as one matrix, when small enough to beat axis-wise sums."""
        if len(self.M) > 256:
            return None
        return _joint_transposed(tuple((P.shape, P.tobytes()) for P in self.P))

    def carry(self, S: np.ndarray) -> np.ndarray:
        """sum_s P(s -> theta) S_s for [mode, ...] arrays (the units' chains are independent)."""
        if self.dense is not None:
            return _product(self.dense, S.reshape(len(S), -1)).reshape(S.shape)
        sizes = tuple(len(P) for P in self.P)
        T = S.reshape((*sizes, -1))
        for axis, P in enumerate(self.P):
            front = np.moveaxis(T, axis, 0)
            flat = _product(P.T, front.reshape(len(P), -1)).reshape(front.shape)
            T = np.moveaxis(flat, 0, axis)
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
            keep = [ax for ax in range(len(sizes)) if (sub != sub.take([0], axis=ax)).any()]
            for ax in reversed(range(len(sizes))):
                if ax not in keep:
                    sub = sub.take(0, axis=ax)
            block = NoisyJumpSystem(
                sub.reshape(-1, len(idx), len(idx)),
                np.zeros(0),
                np.zeros(0),
                tuple(self.P[ax] for ax in keep),
                {},
            )
            worst = max(worst, block.block_growth())
        return worst

    def block_growth(self) -> float:
        """The radius of this system's map: a dense eigenproblem when small (ARPACK beyond;
        X -> M X M^T has eigenvalues lambda_i lambda_j, so a complex pair of M puts three of
        one modulus on top, where plain power iteration oscillates). The dense one on
        symmetric S only: the map keeps the PSD cone, so its radius has a PSD eigenvector
        (Krein-Rutman), and the problem is half the size (4 modes x 8 states: 144 instead of
        256 unknowns, 3.8 against 56 ms at load 14)."""
        modes, s = self.M.shape[:2]
        if modes == 1:
            return spectral_radius(self.M[0]) ** 2
        dim = modes * s * s
        iu, ju = np.triu_indices(s)
        if modes * len(iu) <= 150:
            P = np.ones((1, 1))
            for Pk in self.P:
                P = np.kron(P, Pk)
            KM = np.einsum("tai,tbj->tabij", self.M, self.M).reshape(modes, s * s, s * s)
            L = (P.T[:, :, None, None] * KM[:, None]).transpose(0, 2, 1, 3).reshape(dim, dim)
            base = np.arange(modes)[:, None] * s * s
            upper, lower = (base + iu * s + ju).ravel(), (base + ju * s + iu).ravel()
            off = np.tile(iu != ju, modes)  # an off-diagonal entry stands for both of its places
            L = L[upper]
            return spectral_radius(L[:, upper] + L[:, lower] * off)
        # SciPy only here: the launcher's precision horizon loads none for a stable A
        import scipy.sparse.linalg

        op = scipy.sparse.linalg.LinearOperator(
            (dim, dim), matvec=lambda v: self._map(v.reshape(modes, s, s)).ravel(), dtype=float
        )
        # The map keeps the PSD cone: start inside it, where its Perron vector lives.
        v0 = np.broadcast_to(np.eye(s), (modes, s, s)).ravel() / modes
        vals = scipy.sparse.linalg.eigs(
            op, k=1, which="LM", v0=v0, tol=1e-12, ncv=24, return_eigenvectors=False
        )
        return float(np.abs(vals).max())

    def _map(self, S: np.ndarray) -> np.ndarray:
        return self.M @ self.carry(S) @ np.transpose(self.M, (0, 2, 1))


@functools.lru_cache(maxsize=64)
def _joint_transposed(chains: tuple) -> np.ndarray:
    """kron of the chains' P (itertools.product order: the first varies slowest), transposed;
    cached: the transient builds a system per step while the filter's K(k) settles."""
    P = np.ones((1, 1))
    for shape, data in chains:
        P = np.kron(P, np.frombuffer(data).reshape(shape))
    P = P.T.copy()
    P.flags.writeable = False
    return P


def _product(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B in column blocks that OpenBLAS keeps on one thread (see ONE_THREAD_MNK)."""
    width = max(1, ONE_THREAD_MNK // max(1, A.shape[0] * A.shape[1]))
    if B.shape[1] <= width:
        return A @ B
    out = np.empty((A.shape[0], B.shape[1]))
    for j in range(0, B.shape[1], width):
        np.matmul(A, B[:, j : j + width], out=out[:, j : j + width])
    return out


def stationary(sys: NoisyJumpSystem) -> np.ndarray:
    """sum_theta S_theta at the fixed point of the moments' map (mean-square stable loop).

    The mode-free part a (rows alike in every mode that read only a: the filters' errors, the
    noise history) is one Lyapunov equation; only the rest b iterates, over the modes, on the
    smaller blocks S_ba and S_bb (see `_split`)."""
    pi = sys.stationary_modes()
    modes, s = sys.M.shape[:2]
    if modes == 1:  # the Lyapunov equation S = M S M^T + N
        M, c = sys.M[0], sys.c[0]
        Mq = M @ np.linalg.solve(np.eye(s) - M, c)
        return lyapunov(M, np.outer(Mq, c) + np.outer(c, Mq) + np.outer(c, c) + sys.W[0])
    source = pi[:, None, None] * (sys.c[:, :, None] * sys.c[:, None, :] + sys.W)
    if np.any(sys.c):  # first moments: q = M carry(q) + pi c, then their cross terms
        q = _iterate(lambda q: np.einsum("aij,aj->ai", sys.M, sys.carry(q)), pi[:, None] * sys.c)
        Mt = np.einsum("aij,aj->ai", sys.M, sys.carry(q))
        cross = Mt[:, :, None] * sys.c[:, None, :]
        source = source + cross + np.transpose(cross, (0, 2, 1))
    a, b = mode_free(sys)
    if not (a.size and b.size):
        return _iterate(sys._map, source).sum(axis=0)
    return _split(sys, pi, source, a, b)


def mode_free(sys: NoisyJumpSystem) -> tuple[np.ndarray, np.ndarray]:
    """(a, b): the states whose rows of M and c are the same in every mode and that read only
    states of a, and the rest (index arrays, in order)."""
    M, c = sys.M, sys.c
    a = (M[:1] == M).all(axis=(0, 2)) & (c == c[:1]).all(axis=0)
    reads = (M != 0).any(axis=0)
    while (bad := a & reads[:, ~a].any(axis=1)).any():
        a &= ~bad
    W = sys.W[:, a][:, :, a]
    if not (W[:1] == W).all():  # its noise differs by mode: iterate it all
        a[:] = False
    return np.flatnonzero(a), np.flatnonzero(~a)


def _split(sys: NoisyJumpSystem, pi, source, a, b) -> np.ndarray:
    """The fixed point by blocks, M_theta = [[F, 0], [M_ba, M_bb]] (rows a, then b).

    x_a does not see the modes, so S_aa,theta = pi_theta S_aa and T_aa,theta = pi_theta S_aa
    (pi stationary); with N the source (noise, and c's cross terms) and T_xy = carry(S)_xy:

        S_aa = F S_aa F^T + sum_theta N_aa,theta                        (one Lyapunov equation)
        S_ba = M_bb T_ba F^T + pi M_ba S_aa F^T + N_ba                  (rate rho(M_bb) rho(F))
        S_bb = M_bb T_bb M_bb^T + pi M_ba S_aa M_ba^T + M_ba T_ab M_bb^T + M_bb T_ba M_ba^T
               + N_bb                                                   (the attacked block)
    """
    sp = Split.of(sys, a, b)
    F, Mba, Mbb = sp.F, sp.Mba, sp.Mbb
    MbbT = np.transpose(Mbb, (0, 2, 1))
    Saa = lyapunov(F, source[:, a][:, :, a].sum(axis=0))
    p = pi[:, None, None]
    X = _iterate(lambda X: Mbb @ sys.carry(X) @ F.T, p * (Mba @ Saa @ F.T) + source[:, b][:, :, a])
    E = Mba @ np.transpose(sys.carry(X), (0, 2, 1)) @ MbbT
    D = p * (Mba @ Saa @ np.transpose(Mba, (0, 2, 1))) + E + np.transpose(E, (0, 2, 1))
    Y = _iterate(lambda Y: Mbb @ sys.carry(Y) @ MbbT, D + source[:, b][:, :, b])
    S = np.empty(sys.M.shape[1:])
    Xs = X.sum(axis=0)
    S[np.ix_(a, a)], S[np.ix_(b, a)], S[np.ix_(a, b)] = Saa, Xs, Xs.T
    S[np.ix_(b, b)] = Y.sum(axis=0)
    return S


def lyapunov(M: np.ndarray, N: np.ndarray) -> np.ndarray:
    """S = M S M^T + N for a Schur M, by doubling (Smith): S = sum_k M^k N M^kT."""
    S = N
    for _ in range(200):
        dS = M @ S @ M.T
        S, M = S + dS, M @ M
        if np.abs(dS).max() <= 1e-18 * np.abs(S).max():
            break
    return S


def _iterate(fixed, rhs: np.ndarray) -> np.ndarray:
    """x = fixed(x) + rhs for a contraction `fixed`, iterated from rhs until what is left,
    the last change times 1 / (1 - its rate), is below 1e-10 of x. The rate is the largest of
    the last four ratios of changes: with the last one alone, slow cells of the sweep grid
    (growth 0.93-0.96) stopped 1-3e-8 short of a 1e-17 iteration; so within 4e-10, 10 % more
    steps on paper-example-1-robust (177)."""
    x, changes = rhs, []
    for k in range(MAX_ITER):
        new = fixed(x) + rhs
        changes.append(float(np.abs(new - x).max()))
        x = new
        if not changes[-1]:  # an exact fixed point (no noise: zero)
            break
        if k > 5 and changes[-5] > 0:
            rate = min(max(b / a for a, b in itertools.pairwise(changes[-5:])), 1 - 1e-6)
            if changes[-1] / (1 - rate) <= 1e-10 * float(np.abs(x).max()):
                break
    return x


@dataclasses.dataclass(frozen=True, eq=False)
class Split:
    """One system by blocks, M_theta = [[F, 0], [M_ba, M_bb]]: the mode-free states a (one F,
    c_a, W_aa in every mode), then the rest b per mode."""

    sys: NoisyJumpSystem
    a: np.ndarray
    b: np.ndarray
    F: np.ndarray
    ca: np.ndarray
    Waa: np.ndarray
    Mba: np.ndarray
    Mbb: np.ndarray
    cb: np.ndarray
    Wba: np.ndarray
    Wbb: np.ndarray

    @classmethod
    def of(cls, sys: NoisyJumpSystem, a: np.ndarray, b: np.ndarray) -> Split | None:
        """The blocks, or None where a is not mode-free in `sys`."""
        Ma, c, W = sys.M[:, a], sys.c[:, a], sys.W[:, a]
        Waa = W[:, :, a]
        if not (
            (Ma[:1] == Ma).all()
            and not Ma[:, :, b].any()
            and (c[:1] == c).all()
            and (Waa[:1] == Waa).all()
        ):
            return None
        Mb, Wb = sys.M[:, b], sys.W[:, b]
        return cls(
            sys,
            a,
            b,
            Ma[0][:, a],
            c[0],
            Waa[0],
            Mb[:, :, a],
            Mb[:, :, b],
            sys.c[:, b],
            Wb[:, :, a],
            Wb[:, :, b],
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Moments:
    """E[x 1{theta}] and E[x x^T 1{theta}] of x(k), theta the mode of step k-1, by blocks: the
    mode-free states a as one q_a and S_aa (times pi_theta), the rest b per mode (`_split`'s
    blocks, step by step: the transient from x0)."""

    a: np.ndarray
    b: np.ndarray
    pi: np.ndarray
    qa: np.ndarray
    Saa: np.ndarray
    qb: np.ndarray
    Sba: np.ndarray
    Sbb: np.ndarray

    @classmethod
    def start(cls, x0: np.ndarray, pi: np.ndarray, a: np.ndarray, b: np.ndarray) -> Moments:
        """The moments of x(0) = x0 with the modes' start distribution.

        Args:
            x0: [size] the initial state.
            pi: [mode] the modes' start distribution.
            a: the indices of the mode-free states.
            b: the indices of the other states.
        """
        xa, xb = x0[a], x0[b]
        p = pi[:, None, None]
        return cls(
            a,
            b,
            pi,
            xa,
            np.outer(xa, xa),
            pi[:, None] * xb,
            p * np.outer(xb, xa),
            p * np.outer(xb, xb),
        )

    def step(self, sp: Split) -> Moments:
        """The moments of x(k+1): Prop. 3.35 by blocks (as `_split`, with first moments)."""
        F, ca, Mba, Mbb, cb = sp.F, sp.ca, sp.Mba, sp.Mbb, sp.cb
        pi = sp.sys.carry(self.pi)
        p = pi[:, None, None]
        Fq = F @ self.qa
        Tba, Tbb, tb = sp.sys.carry(self.Sba), sp.sys.carry(self.Sbb), sp.sys.carry(self.qb)
        Mtb = pi[:, None] * (Mba @ self.qa) + np.einsum("tij,tj->ti", Mbb, tb)
        Saa = F @ self.Saa @ F.T + np.outer(Fq, ca) + np.outer(ca, Fq) + np.outer(ca, ca) + sp.Waa
        MbbT = np.transpose(Mbb, (0, 2, 1))
        MbaS = Mba @ self.Saa
        Sba = (p * MbaS + Mbb @ Tba) @ F.T + Mtb[:, :, None] * ca
        Sba += p * (cb[:, :, None] * (Fq + ca) + sp.Wba)
        E = Mba @ np.transpose(Tba, (0, 2, 1)) @ MbbT
        Sbb = p * (MbaS @ np.transpose(Mba, (0, 2, 1)) + sp.Wbb) + E + np.transpose(E, (0, 2, 1))
        Sbb += Mbb @ Tbb @ MbbT
        cross = Mtb[:, :, None] * cb[:, None, :]
        Sbb += cross + np.transpose(cross, (0, 2, 1)) + p * (cb[:, :, None] * cb[:, None, :])
        return Moments(self.a, self.b, pi, Fq + ca, Saa, Mtb + pi[:, None] * cb, Sba, Sbb)

    def second(self) -> np.ndarray:
        """sum_theta E[x x^T 1{theta}]."""
        a, b = self.a, self.b
        S = np.empty((len(a) + len(b),) * 2)
        Sba = self.Sba.sum(axis=0)
        S[np.ix_(a, a)], S[np.ix_(b, a)], S[np.ix_(a, b)] = self.Saa, Sba, Sba.T
        S[np.ix_(b, b)] = self.Sbb.sum(axis=0)
        return S

    def per_mode(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, q) per mode in full, for NoisyJumpSystem.step."""
        a, b = self.a, self.b
        modes, n = len(self.pi), len(a) + len(b)
        S, q = np.empty((modes, n, n)), np.empty((modes, n))
        S[:, a[:, None], a] = self.pi[:, None, None] * self.Saa
        S[:, b[:, None], a] = self.Sba
        S[:, a[:, None], b] = np.transpose(self.Sba, (0, 2, 1))
        S[:, b[:, None], b] = self.Sbb
        q[:, a], q[:, b] = self.pi[:, None] * self.qa, self.qb
        return S, q
