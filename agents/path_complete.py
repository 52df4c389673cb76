"""Path-complete quadratic Lyapunov functions: an upper bound on a constrained JSR by an SDP.

For x(k+1) = M_theta(k) x(k), theta(k) a walk of a graph with edges u -> v (v may follow u),
quadratic functions V_v(x) = x^T P_v x, one per node, with

    P_v >= I,    M_u^T P_v M_u <= gamma^2 P_u   on every edge u -> v,

prove ||M_theta(k-1) ... M_theta(0)|| <= c gamma^k along every walk, so the constrained joint
spectral radius is at most gamma (Ahmadi, Jungers, Parrilo & Roozbehani, "Joint spectral radius
and path-complete graph Lyapunov functions", SIAM J. Control Optim. 52, 2014; the node-wise
graph is path-complete for the constraint itself, Philippe, Essick, Dullerud & Jungers,
Automatica 2016). For a fixed gamma the conditions are an LMI feasibility problem (cvxpy with
Clarabel); gamma is bisected. The bound returned is not the solver's gamma but the one its
P_v certify, recomputed here: max over edges ||R_v M_u R_u^-1||_2 with P = R^T R.

cvxpy is the optional extra testudo[worst-case], imported only in :func:`certify`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

MAX_UNKNOWNS = 6000  # nodes x k (k + 1) / 2: the largest SDP solved (else the norm bound)
TOLERANCE = 5e-4  # bisection: stop when (hi - lo) <= this x hi
MAX_STEPS = 30
CAP = 1e6  # P_v <= CAP I: keeps the homogeneous problem bounded for the solver
EXTRA = "testudo[worst-case]"


@dataclasses.dataclass(frozen=True, eq=False)
class Certificate:
    """Node norms P_v = R_v^T R_v under which every edge's step is at most gamma.

    Attributes:
        gamma: the certified bound on the constrained JSR.
        R: [node, k, k] upper-triangular factors of the P_v.
        steps: SDPs solved.
    """

    gamma: float
    R: np.ndarray
    steps: int


def certified_gamma(M: np.ndarray, G: np.ndarray, R: np.ndarray) -> float:
    """max over edges u -> v of ||R_v M_u R_u^-1||_2: what the node norms R prove."""
    src, dst = np.nonzero(G)
    E = R[dst] @ M[src] @ np.linalg.inv(R)[src]
    return float(np.linalg.norm(E, 2, axis=(1, 2)).max())


def lift(M: np.ndarray, G: np.ndarray, memory: int) -> tuple[np.ndarray, np.ndarray]:
    """The graph of memory m: its nodes the walks (u_1 .. u_m) of G, with M_u1, and
    (u_1 .. u_m) -> (u_2 .. u_m, v) where G[u_m, v]. A Lyapunov function per walk is
    path-complete for the same constraint and at least as tight as one per node (it may
    ignore all but u_1): the bound tends to the CJSR as m grows (Philippe et al. 2016)."""
    walks = [(u,) for u in range(len(M))]
    for _ in range(memory - 1):
        walks = [(*w, int(v)) for w in walks for v in np.flatnonzero(G[w[-1]])]
    index = {w: i for i, w in enumerate(walks)}
    Gm = np.zeros((len(walks), len(walks)), dtype=bool)
    for i, w in enumerate(walks):
        for v in np.flatnonzero(G[w[-1]]):
            Gm[i, index[(*w[1:], int(v))]] = True
    return M[[w[0] for w in walks]], Gm


def size_problem(M: np.ndarray) -> str | None:
    """Why the SDP is too large for `M` [node, k, k] (None: it is not)."""
    N, k = M.shape[:2]
    unknowns = N * k * (k + 1) // 2
    if unknowns > MAX_UNKNOWNS:
        return (f"the SDP bound is too large: {N} nodes x {k} states ({unknowns} unknowns, "
                f"limit {MAX_UNKNOWNS}); rho_up from norms of products")  # fmt: skip
    return None


def certify(
    M: np.ndarray,
    G: np.ndarray,
    lo: float,
    hi: float,
    *,
    first: float | None = None,
    max_steps: int = MAX_STEPS,
) -> tuple[Certificate | None, str]:
    """The smallest gamma in [lo, hi] the LMIs certify, by bisection: (certificate or None,
    a note saying why none: no solver, too large, or no gamma below hi found).

    Args:
        M: [node, k, k] the matrix of each node.
        G: [node, node] bool, G[u, v]: v may follow u.
        lo: a lower bound on the CJSR (the bisection's start).
        hi: an upper bound already known (the norms').
        first: the gamma tried first (default: just above lo).
        max_steps: the most SDPs solved.
    """
    too_big = size_problem(M)
    if too_big is not None:
        return None, too_big
    try:  # the optional extra, here only: `import testudo` and `check` need none of it
        import cvxpy as cp
    except ImportError:
        return None, f"no SDP solver: install {EXTRA} (cvxpy, Clarabel) for the path-complete bound"
    N, k = M.shape[:2]
    scale = max(float(np.abs(M).max()), 1e-300)
    Ms = M / scale  # the LMIs are homogeneous in gamma: solve at gamma / scale
    P = [cp.Variable((k, k), symmetric=True) for _ in range(N)]
    g2 = cp.Parameter(nonneg=True)
    eye = np.eye(k)
    cons = []
    for v in range(N):
        cons += [P[v] >> eye, P[v] << CAP * eye]
    for u, v in zip(*np.nonzero(G), strict=True):
        X = Ms[u].T @ P[v] @ Ms[u]
        cons.append(g2 * P[u] - (X + X.T) / 2 >> 0)
    prob = cp.Problem(cp.Minimize(0), cons)
    best: Certificate | None = None
    lo, hi0 = max(lo, 0.0), hi
    steps = 0
    if first is None and lo > 0:
        first = min(hi, lo * (1 + 10 * TOLERANCE))
    while steps < max_steps and hi - lo > TOLERANCE * hi:
        g = first if not steps and first is not None and lo < first < hi else (lo + hi) / 2
        g2.value = (g / scale) ** 2
        steps += 1
        R = _solve(prob, P, cp)
        gamma = None if R is None else certified_gamma(M, G, R)
        if gamma is not None and gamma <= g * (1 + 1e-3):
            if best is None or gamma < best.gamma:
                best = Certificate(gamma, R, steps)
            hi = min(g, gamma)
        else:
            lo = g
    if best is None:
        return None, f"the SDP certified no bound below the norms' {hi0:.6g}"
    return dataclasses.replace(best, steps=steps), ""


def _solve(prob, P, cp) -> np.ndarray | None:
    """The node factors R_v of a solution (None: infeasible, failed, or P not definite)."""
    try:
        with warnings.catch_warnings():  # "may be inaccurate": the certificate is rechecked
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL if "CLARABEL" in cp.installed_solvers() else cp.SCS)
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    try:
        return np.stack([np.linalg.cholesky((p.value + p.value.T) / 2).T for p in P])
    except np.linalg.LinAlgError:
        return None
