"""Attack-aware gains: the exact mean-square growth of the attacked loop, and gains minimising it.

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

The design minimises that growth over per-follower gains G_i (m n numbers per follower, the
graph's weights fixed), group by group, by Nelder-Mead from the common Theorem 1 gain, keeping
rho(A_x) < 1 (Theorem 1) as a constraint. Noise and estimation error are not in that
objective. The other objective, "floor", minimises the exact stationary floor of the whole
noisy loop (agents/exact_floor.py) instead, group by group from upstream, with the same
constraint and mean-square stability as a penalty (docs/robust-design.md).
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse.linalg

from testudo.agents.chains import Chain, follower_groups
from testudo.agents.design import design_common_gain, designed_text
from testudo.agents.exact_floor import exact_floor
from testudo.agents.theory import SCHUR_MARGIN, closed_loop_matrix, spectral_radius
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import ArgumentError, CoverageError
from testudo.model.scenario import Scenario, parse_scenario

# mapper(fn, [(task name, args), ...]) -> [fn(*args), ...] in order (testudo.api.tasks)
Mapper = Callable[[Callable, list[tuple[str, tuple]]], list]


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


@dataclasses.dataclass(frozen=True, eq=False)
class RobustDesign:
    """Per-follower gains minimising the attacked loop's mean-square growth."""

    gains: tuple[np.ndarray, ...]
    ms_growth: float  # exact per-step factor of E||e||^2 under the attack (< 1: stable)
    start_gains: tuple[np.ndarray, ...]
    start_ms_growth: float
    rho_closed_loop: float  # Theorem 1's rho(A_x) of the result
    groups: tuple[tuple[int, ...], ...]  # 1-based follower ids per strongly connected group
    group_ms_growth: tuple[float, ...]
    evaluations: int
    objective: str = "growth"
    floor: float | None = None  # the exact floor at the result (None: none or not exact)
    start_floor: float | None = None

    @property
    def stable(self) -> bool:
        """Whether the design is mean-square stable under the attack and Schur without it (both
        with the margin SCHUR_MARGIN).
        """
        return self.ms_growth < 1 - SCHUR_MARGIN and self.rho_closed_loop < 1 - SCHUR_MARGIN

    @property
    def reason(self) -> str:
        """One sentence: how E||e||^2 grows under the attack (and from the start gains), and
        rho(A_x)."""
        r = (
            f"E||e||^2 changes by x{self.ms_growth:.6g} per step under the attack (RMS "
            f"x{np.sqrt(self.ms_growth):.6g}; from x{self.start_ms_growth:.6g} at the start "
            f"gains), rho(A_x) = {self.rho_closed_loop:.6g}"
        )
        if self.stable:
            return "mean-square stable under the attack: " + r
        return "no mean-square stable gains found: " + r

    def to_json(self) -> dict:
        """The design as JSON (`testudo design --attacks --json`)."""
        return {
            "gains": [G.tolist() for G in self.gains],
            "rho_closed_loop": self.rho_closed_loop,
            "ms_growth": self.ms_growth,
            "rms_growth": float(np.sqrt(self.ms_growth)),
            "start_gains": [G.tolist() for G in self.start_gains],
            "start_ms_growth": self.start_ms_growth,
            "groups": [list(g) for g in self.groups],
            "group_ms_growth": list(self.group_ms_growth),
            "stable": self.stable,
            "evaluations": self.evaluations,
            "objective": self.objective,
            "floor_exact": self.floor,
            "start_floor_exact": self.start_floor,
            "reason": self.reason,
        }


def _group_key(loop: AttackedLoop, group: Sequence[int]) -> tuple:
    """What a group's jump system depends on besides its gains (equal keys: equal problems)."""
    idx = list(group)
    outside = [j for j in range(len(loop.b)) if j not in idx]
    upstream = tuple(
        tuple(sorted(loop.adjacency[i, outside][loop.adjacency[i, outside] != 0])) for i in idx
    )
    return (
        loop.adjacency[np.ix_(idx, idx)].tobytes(),
        loop.b[idx].tobytes(),
        tuple((loop.chains[i].P.tobytes(), loop.chains[i].hit.tobytes()) for i in idx),
        upstream,
    )


def design_attack_aware(
    scenario: Scenario,
    *,
    start: Sequence[np.ndarray] | None = None,
    restarts: int = 2,
    maxiter: int = 400,
    objective: str = "growth",
    mapper: Mapper | None = None,
) -> RobustDesign:
    """Minimise the exact attacked growth (or floor) over per-follower gains, group by group.

    Args:
        scenario: a scenario with "predict" compensation and a receiver-scope attack.
        start: gains to start from; by default the common Theorem 1 gain of agents/design.py.
        restarts: Nelder-Mead runs per group after the first, each from the previous best.
        maxiter: iterations per Nelder-Mead run and gain entry.
        objective: "growth" (the noise-free loop's mean-square growth) or "floor" (the exact
            stationary floor of the noisy loop, agents/exact_floor.py; groups from upstream).
        mapper: with the growth objective, run each group's search as a task: mapper(fn,
            [(name, args), ...]) -> [fn(*args), ...] in order. A group's growth depends on its
            own gains only, so every candidate group is searched at once and the serial walk
            below then takes the same results: the same gains, bit for bit. The floor objective
            sees the upstream gains, so its groups stay one after the other.
    """
    if objective not in ("growth", "floor"):
        raise ArgumentError(f"objective: {objective!r} is not 'growth' or 'floor'")
    loop = AttackedLoop.of(scenario)
    if start is None:
        start = design_common_gain(scenario).gains
    start = [np.array(G, dtype=float) for G in start]
    gains = list(start)
    solved: dict[tuple, np.ndarray] = {}
    count = 0
    start_growth = {g: group_growth(loop.system(start, g)) for g in loop.groups}
    worst = 0.0  # the slowest group optimised so far sets the loop's rate
    # Worst groups first; a group already faster than that keeps its start gains (pushing it
    # further only buys aggressive, noise-amplifying gains, e.g. deadbeat for a leaf). The
    # floor objective sees the noise: every group, upstream first.
    order = (
        sorted(loop.groups, key=lambda g: -start_growth[g])
        if objective == "growth"
        else list(loop.groups)
    )
    ahead: dict[tuple, tuple] = {}  # (key, start gains) -> a search done as a task
    if mapper is not None and objective == "growth":
        todo = {(_group_key(loop, g), _start_key(start, g)): g for g in reversed(order)}
        jobs = [(f"group {[i + 1 for i in g]}", (scenario, loop, start, g, restarts, maxiter,
                 objective)) for g in todo.values()]  # fmt: skip
        ahead = dict(zip(todo, mapper(search_group, jobs), strict=True))
    for group in order:
        key = _group_key(loop, group)
        if objective == "growth" and start_growth[group] <= worst:
            continue
        if key in solved:
            for k, i in enumerate(group):
                gains[i] = solved[key][k]
            continue
        found = ahead.get((key, _start_key(gains, group)))
        if found is None:
            found = search_group(scenario, loop, gains, group, restarts, maxiter, objective)
        new, best, evaluations = found
        count += evaluations
        for k, i in enumerate(group):
            gains[i] = new[k]
        solved[key] = list(new)
        worst = max(worst, best)
    gains = [np.array([[float(format(v, ".8g")) for v in r] for r in G]) for G in gains]
    per_group = tuple(group_growth(loop.system(gains, g)) for g in loop.groups)
    floors = (
        (
            exact_floor(with_gains(scenario, gains), settle=False).floor,
            exact_floor(with_gains(scenario, start), settle=False).floor,
        )
        if objective == "floor"
        else (None, None)
    )
    return RobustDesign(
        gains=tuple(gains),
        ms_growth=max(per_group),
        start_gains=tuple(start),
        start_ms_growth=loop.ms_growth(start),
        rho_closed_loop=loop.rho_closed_loop(gains),
        groups=tuple(tuple(i + 1 for i in g) for g in loop.groups),
        group_ms_growth=per_group,
        evaluations=count,
        objective=objective,
        floor=floors[0],
        start_floor=floors[1],
    )


def _start_key(gains: Sequence[np.ndarray], group: Sequence[int]) -> tuple:
    return tuple(np.asarray(gains[i]).tobytes() for i in group)


def search_group(
    scenario: Scenario,
    loop: AttackedLoop,
    gains: Sequence[np.ndarray],
    group: Sequence[int],
    restarts: int,
    maxiter: int,
    objective: str,
) -> tuple[list[np.ndarray], float, int]:
    """Nelder-Mead over one group's gains from `gains` (the others fixed): the group's new
    gains, the best cost and the number of cost evaluations (a task of the design)."""
    m, n = loop.m, loop.n
    count = [0]

    def unpack(x: np.ndarray) -> list[np.ndarray]:
        out = list(gains)
        for k, i in enumerate(group):
            out[i] = x[k * m * n : (k + 1) * m * n].reshape(m, n)
        return out

    def cost(x: np.ndarray) -> float:
        count[0] += 1
        trial = unpack(x)
        rho = loop.group_rho(trial, group)
        if not rho < 1 - 1e-6:  # Theorem 1 as a constraint (and NaN-safe)
            return 10.0 + min(rho, 1e6)
        try:
            if objective == "floor":
                return floor_cost(scenario, trial)
            return group_growth(loop.system(trial, group))
        except (np.linalg.LinAlgError, scipy.sparse.linalg.ArpackError):
            return 20.0

    x = np.concatenate([np.asarray(gains[i]).ravel() for i in group])
    best = cost(x)
    for _ in range(restarts + 1):
        res = scipy.optimize.minimize(
            cost,
            x,
            method="Nelder-Mead",
            options={"maxiter": maxiter * len(x), "xatol": 1e-7, "fatol": 1e-10, "adaptive": True},
        )
        if res.fun < best:
            x, best = res.x, float(res.fun)
    new = unpack(x)
    return [new[i] for i in group], best, count[0]


def with_gains(scenario: Scenario, gains: Sequence[np.ndarray]) -> Scenario:
    """`scenario` with these follower gains."""
    agents = (
        scenario.agents[0],
        *(
            dataclasses.replace(a, gain=np.array(G))
            for a, G in zip(scenario.agents[1:], gains, strict=True)
        ),
    )
    return dataclasses.replace(scenario, agents=agents)


def floor_cost(scenario: Scenario, gains: Sequence[np.ndarray]) -> float:
    """The exact floor at these gains; 1e6 times the growth where there is none."""
    res = exact_floor(with_gains(scenario, gains), settle=False)
    if res.floor is None:
        return 1e6 * (res.ms_growth or 2.0)
    return res.floor


def attack_words(scenario: Scenario) -> str:
    """The attacks the design saw, in a few words."""
    att = scenario.attack
    words = [f"alpha = {att.probability:g}, d = {att.max_burst}"] if att.probability > 0 else []
    words += [f"Gilbert-Elliott p = {m.p:g}, r = {m.r:g}" for m in att.markov]
    return "; ".join(words) or "none"


_WHAT = {"growth": "mean-square growth", "floor": "noise floor"}


def write_robust(scenario: Scenario, design: RobustDesign, out_path: str | Path) -> Scenario:
    """Write `scenario` with the design's gains to `out_path`; return the reloaded copy."""
    out = Path(out_path)
    note = (
        f"Generated by `testudo design --attacks` from {scenario.path} ({scenario.name}):\n"
        f"per-follower gains minimising the exact {_WHAT[design.objective]} under the file's "
        "attack\n"
        f"({attack_words(scenario)}): E||e||^2 "
        f"x{design.ms_growth:.6g} per step (< 1: mean-square stable),\n"
        f"rho(A_x) = {design.rho_closed_loop:.6g} (Theorem 1 needs < 1); docs/robust-design.md.\n"
        "Everything below is the source file, comments included, except the follower gains\n"
        "(marked `# designed`), name and description."
    )
    old = tomllib.loads(scenario.text).get("description")
    desc = (
        f"{old}; attack-aware gains by testudo design --attacks, E||e||^2 "
        f"x{design.ms_growth:.4g} per step under the attack"
        if old
        else None
    )
    text = designed_text(scenario, list(design.gains), name=out.stem, note=note, description=desc)
    reloaded = parse_scenario(text, str(out))
    for want, agent in zip(design.gains, reloaded.agents[1:], strict=True):
        assert np.array_equal(agent.gain, want), "gain round trip through TOML"
    out.write_text(text, encoding="utf-8")
    return reloaded
