"""The exact mean-square growth of the attacked loop: a Markov jump linear system per group.

Theorem 1 looks at A_x only; the attack rate alpha does not enter it. Under DoS the error system
is a Markov jump linear system. Noise-free, with perfect estimates and "predict" compensation
((7)-(8) with u^ = u_0, so the leader's prediction is exact), in error coordinates
e_i = z_i - z_0 and for receiver-scope attacks:

    p_ij(k) = A p_ij(k-1)  if receiver i is attacked at step k,  e_j(k) otherwise   (7)
    e_i(k+1) = A e_i(k) + B_bar G_i (sum_j a_ij p_ij(k) - (g_i + b_i) e_i(k))       (9), (5)

for each follower-to-follower edge j -> i. The state x(k) = (e(k), p(k-1)) jumps as
x(k+1) = M_theta x(k), theta(k) the attack pattern drawn at step k. Receiver i's attacks are a
Markov chain on its run length r_i = 0..d (r -> r+1 with probability alpha while r < d, else
-> 0); theta is the vector of runs. With S_theta(k) = E[x(k) x(k)^T 1{theta(k-1) = theta}]

    S_theta'(k+1) = M_theta' (sum_theta P(theta -> theta') S_theta(k)) M_theta'^T,

a linear map on the second moments. Its spectral radius rho is the per-step growth of
E||e||^2 (Costa, Fragoso, Marques, "Discrete-time Markov jump linear systems", ch. 3); the loop
is mean-square stable iff rho < 1, and sqrt(rho) is the RMS factor that
`agents.theory.attacked_growth` estimates by Monte Carlo.

The followers split into strongly connected groups of the follower graph. Every jump matrix is
block triangular over them (a group hears only itself and upstream groups), so the map's
spectral radius is the largest of the groups' own maps, each with only its own receivers'
chains, its e_i and the p_ij of the edges into it (an upstream e_j is zero there). That keeps
the chain small: (d + 1)^2 modes for the loop 1 <-> 2 of the paper's topology.

agents/robust_design.py minimises this growth over the followers' gains; agents/attack_theory.py
reports it for `testudo check`.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence

import numpy as np
import scipy.sparse.linalg

from testudo.agents.chains import Chain, follower_groups
from testudo.agents.theory import closed_loop_matrix, spectral_radius
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import CoverageError
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class JumpSystem:
    """The attacked error system of one follower group as a Markov jump linear system.

    Attributes:
        M: [mode, s, s] the jump matrices, one per joint chain state theta.
        P: per group member, its receiver chain's transition matrix (rows: from).
        members: the group's 0-based follower indices; the state is their e_i, then p_ij.
    """

    M: np.ndarray
    P: tuple[np.ndarray, ...]
    members: tuple[int, ...]

    @property
    def size(self) -> int:
        """The state dimension of the jump system (the columns of M)."""
        return self.M.shape[1]

    def step(self, S: np.ndarray) -> np.ndarray:
        """One step of the second-moment recursion; S is [mode, s, s] in mode order."""
        sizes = tuple(len(P) for P in self.P)
        T = S.reshape((*sizes, self.size, self.size))
        for axis, P in enumerate(self.P):
            # sum over the old state of this receiver: new[r'] = sum_r P[r, r'] old[r]
            T = np.moveaxis(np.tensordot(P, T, axes=([0], [axis])), 0, axis)
        T = T.reshape(S.shape)
        return self.M @ T @ np.transpose(self.M, (0, 2, 1))


def jump_system(
    A: np.ndarray,
    BG: Sequence[np.ndarray],
    adjacency: np.ndarray,
    b: np.ndarray,
    members: Sequence[int],
    alpha: float,
    d: int,
    targets: Sequence[bool],
) -> JumpSystem:
    """The MJLS of one follower group under Bernoulli DoS; BG[i] = B_bar G_i per follower."""
    chains = [Chain.bernoulli(alpha, d) if targets[i] else Chain.none() for i in range(len(b))]
    return chain_jump_system(A, BG, adjacency, b, members, chains)


def chain_jump_system(
    A: np.ndarray,
    BG: Sequence[np.ndarray],
    adjacency: np.ndarray,
    b: np.ndarray,
    members: Sequence[int],
    chains: Sequence[Chain],
) -> JumpSystem:
    """The MJLS of one follower group, receiver i attacked by `chains[i]` (every follower)."""
    n = A.shape[0]
    members = tuple(members)
    pos = {f: k for k, f in enumerate(members)}
    # Edges into the group; an upstream sender's error is zero in the homogeneous system.
    edges = [(j, i) for i in members for j in range(len(b)) if adjacency[i, j] != 0]
    ne, s = len(members), (len(members) + len(edges)) * n
    g = adjacency.sum(axis=1)
    own = [chains[i] for i in members]
    Ms = []
    for theta in itertools.product(*(range(len(c.hit)) for c in own)):
        hit = [bool(own[k].hit[theta[k]]) for k in range(ne)]
        # p(k) as a function of x(k) = (e(k), p(k-1)): rows of edge q.
        Pk = np.zeros((len(edges) * n, s))
        for q, (j, i) in enumerate(edges):
            rows = slice(q * n, (q + 1) * n)
            if hit[pos[i]]:
                Pk[rows, (ne + q) * n : (ne + q + 1) * n] = A
            elif j in pos:
                Pk[rows, pos[j] * n : (pos[j] + 1) * n] = np.eye(n)
        M = np.zeros((s, s))
        M[ne * n :] = Pk
        for k, i in enumerate(members):
            rows = slice(k * n, (k + 1) * n)
            M[rows, rows] = A - (g[i] + b[i]) * BG[i]
            for q, (_j, r) in enumerate(edges):
                if r == i:
                    M[rows] += adjacency[i, _j] * BG[i] @ Pk[q * n : (q + 1) * n]
        Ms.append(M)
    return JumpSystem(np.array(Ms), tuple(c.P for c in own), members)


def second_moment_matrix(sys: JumpSystem) -> np.ndarray:
    """The second-moment map as a matrix on the stacked row-major vec(S_theta).

    Block (theta', theta) is P(theta -> theta') M_theta' (x) M_theta', since the row-major
    vec(M X M^T) = (M (x) M) vec(X).
    """
    P = np.ones((1, 1))
    for Pk in sys.P:  # itertools.product order: the first member's run varies slowest
        P = np.kron(P, Pk)
    KM = np.einsum("tai,tbj->tabij", sys.M, sys.M).reshape(len(sys.M), sys.size**2, -1)
    L = P.T[:, :, None, None] * KM[:, None]  # [theta', theta, s*s, s*s]
    return L.transpose(0, 2, 1, 3).reshape(P.size * sys.size**2 // P.shape[0], -1)


def group_growth(sys: JumpSystem, *, tol: float = 1e-12) -> float:
    """Spectral radius of the second-moment map: per-step growth of E||x||^2 (exact)."""
    modes, s = sys.M.shape[0], sys.size
    dim = modes * s * s
    if dim <= 64:
        return spectral_radius(second_moment_matrix(sys))
    if dim <= 1024:
        op = second_moment_matrix(sys)
    else:
        op = scipy.sparse.linalg.LinearOperator(
            (dim, dim), matvec=lambda v: sys.step(v.reshape(modes, s, s)).ravel(), dtype=float
        )
    # The map keeps the cone of PSD tuples: start inside it, where its Perron vector lives.
    v0 = np.broadcast_to(np.eye(s), (modes, s, s)).ravel() / modes
    vals = scipy.sparse.linalg.eigs(op, k=1, which="LM", v0=v0, tol=tol, return_eigenvectors=False)
    return float(np.abs(vals).max())


def receiver_chains(scenario: Scenario) -> list[Chain] | None:
    """Per follower, its whole attack as one Markov chain: the Bernoulli run length combined
    with every Gilbert-Elliott chain ([[attack.markov]]) that reaches it; None when some
    attack is no such chain (link scope, periodic, start/stop, budget, delay, or a
    compensation other than "predict"). Windows ([[attack.windows]]) end, so they leave the
    growth as it is and are left out."""
    cfg = scenario.attack
    if scenario.compensation != "predict" or cfg.scope != "receiver":
        return None
    if cfg.periodic or cfg.budget or cfg.delay:
        return None
    if any(m.reach.scope != "receiver" or m.reach.start or m.reach.stop for m in cfg.markov):
        return None
    chains = []
    for a in scenario.agents[1:]:
        c = Chain.bernoulli(cfg.probability, cfg.max_burst) if a.id in cfg.targets else None
        for m in cfg.markov:
            if a.id in m.reach.targets:
                ge = Chain.gilbert_elliott(m.p, m.r, m.loss_good, m.loss_bad)
                c = ge if c is None else c.combined(ge)
        chains.append(Chain.none() if c is None else c)
    return chains


@dataclasses.dataclass(frozen=True, eq=False)
class AttackedLoop:
    """The scenario's data the growth depends on (gains aside): each follower's attack chain."""

    A: np.ndarray
    B_bar: np.ndarray
    adjacency: np.ndarray
    b: np.ndarray
    chains: tuple[Chain, ...]
    groups: tuple[tuple[int, ...], ...]
    m: int
    n: int

    @classmethod
    def of(cls, scenario: Scenario) -> AttackedLoop:
        """The scenario's attacked closed loop, its receivers' attack chains included.

        Args:
            scenario: a scenario with 'predict' compensation and receiver-scope Bernoulli or
                Gilbert-Elliott attacks.

        Raises:
            CoverageError: for any other scenario (the exact attacked growth does not cover it).
        """
        chains = receiver_chains(scenario)
        if chains is None:
            raise CoverageError(
                "the exact attacked growth covers 'predict' compensation and receiver-scope "
                "Bernoulli and Gilbert-Elliott attacks only, with no periodic attacks, "
                f"budget or delay models (got {scenario.compensation!r}, "
                f"{scenario.attack.scope!r})"
            )
        dyn = scenario.dynamics
        adj = scenario.adjacency
        return cls(
            np.array(dyn.A),
            DelayFreeTransform(dyn).B_bar,
            adj,
            scenario.leader_weights,
            tuple(chains),
            tuple(tuple(g) for g in follower_groups(adj)),
            dyn.m,
            dyn.n,
        )

    @property
    def attacked(self) -> bool:
        """Whether any chain ever attacks (a hit in some mode)."""
        return any(c.hit.any() for c in self.chains)

    def system(self, gains: Sequence[np.ndarray], group: Sequence[int]) -> JumpSystem:
        """The jump system of the loop under given gains.

        Args:
            gains: [m, n] one gain G_i per follower.
            group: the followers whose gains share one matrix (the design's grouping).
        """
        BG = [self.B_bar @ G for G in gains]
        return chain_jump_system(self.A, BG, self.adjacency, self.b, group, self.chains)

    def ms_growth(self, gains: Sequence[np.ndarray]) -> float:
        """Per-step growth of E||e||^2 of the whole loop: the worst group's."""
        return max(group_growth(self.system(gains, g)) for g in self.groups)

    def rho_closed_loop(self, gains: Sequence[np.ndarray]) -> float:
        """rho(A_x), the spectral radius of the attack-free closed loop of Theorem 1.

        Args:
            gains: [m, n] one gain G_i per follower.
        """
        return spectral_radius(
            closed_loop_matrix(self.A, self.B_bar, list(gains), self.adjacency, self.b)
        )

    def group_rho(self, gains: Sequence[np.ndarray], group: Sequence[int]) -> float:
        """rho of A_x's diagonal block of one group (A_x is block triangular over groups)."""
        idx = list(group)
        sub = closed_loop_matrix(
            self.A,
            self.B_bar,
            [gains[i] for i in idx],
            self.adjacency[np.ix_(idx, idx)],
            self.b[idx]
            + self.adjacency[np.ix_(idx, [j for j in range(len(self.b)) if j not in idx])].sum(
                axis=1
            ),
        )
        return spectral_radius(sub)
