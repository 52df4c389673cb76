"""Attack-aware gains: per-follower gains minimising the attacked loop's exact growth or floor.

Theorem 1 looks at A_x only; the attack rate alpha does not enter it. The exact mean-square
growth of the attacked, noise-free loop is the spectral radius of a Markov jump linear system's
second-moment map, one per strongly connected follower group (agents/jump_growth.py, which
holds the derivation).

The design minimises that growth over per-follower gains G_i (m n numbers per follower, the
graph's weights fixed), group by group, by Nelder-Mead from the common Theorem 1 gain, keeping
rho(A_x) < 1 (Theorem 1) as a constraint. Noise and estimation error are not in that
objective. The other objective, "floor", minimises the exact stationary floor of the whole
noisy loop (agents/exact_floor.py) instead, group by group from upstream, with the same
constraint and mean-square stability as a penalty (docs/robust-design.md).

The growth's names (AttackedLoop, JumpSystem, group_growth, ...) are re-exported from
agents/jump_growth.py, so code written against this module keeps working.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.sparse.linalg

from testudo.agents.chains import Chain as Chain
from testudo.agents.chains import follower_groups as follower_groups
from testudo.agents.design import design_common_gain, designed_text
from testudo.agents.exact_floor import exact_floor
from testudo.agents.jump_growth import AttackedLoop as AttackedLoop
from testudo.agents.jump_growth import JumpSystem as JumpSystem
from testudo.agents.jump_growth import chain_jump_system as chain_jump_system
from testudo.agents.jump_growth import group_growth as group_growth
from testudo.agents.jump_growth import jump_system as jump_system
from testudo.agents.jump_growth import receiver_chains as receiver_chains
from testudo.agents.jump_growth import second_moment_matrix as second_moment_matrix
from testudo.agents.theory import SCHUR_MARGIN
from testudo.model.errors import ArgumentError
from testudo.model.scenario import Scenario, parse_scenario

# mapper(fn, [(task name, args), ...]) -> [fn(*args), ...] in order (testudo.api.tasks)
Mapper = Callable[[Callable, list[tuple[str, tuple]]], list]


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
    start_growth = {g: group_growth(loop.system(start, g)) for g in loop.groups}
    order = _search_order(loop, start_growth, objective)
    ahead = {}
    if mapper is not None and objective == "growth":
        ahead = _search_ahead(scenario, loop, start, order, mapper, restarts, maxiter)
    gains, count = _walk_groups(scenario, loop, start, order, start_growth, ahead,
                                restarts, maxiter, objective)  # fmt: skip
    return _finish(scenario, loop, start, gains, count, objective)


def _search_order(
    loop: AttackedLoop, start_growth: dict[tuple, float], objective: str
) -> list[tuple[int, ...]]:
    """The groups in the order the design visits them.

    Worst groups first for the growth objective: the slowest group sets the loop's rate, and a
    group already faster than that keeps its start gains (pushing it further only buys
    aggressive, noise-amplifying gains, e.g. deadbeat for a leaf). The floor objective sees
    the noise and the upstream gains: every group, upstream first.
    """
    if objective == "growth":
        return sorted(loop.groups, key=lambda g: -start_growth[g])
    return list(loop.groups)


def _search_ahead(
    scenario: Scenario,
    loop: AttackedLoop,
    start: Sequence[np.ndarray],
    order: Sequence[tuple[int, ...]],
    mapper: Mapper,
    restarts: int,
    maxiter: int,
) -> dict[tuple, tuple]:
    """Every distinct group's search of the growth objective from the start gains, as tasks.

    A group's growth depends on its own gains only, so the serial walk (_walk_groups) finds
    each of its searches here, keyed by (group key, start gains): the same gains, bit for bit.
    """
    todo = {(_group_key(loop, g), _start_key(start, g)): g for g in reversed(order)}
    jobs = [(f"group {[i + 1 for i in g]}", (scenario, loop, start, g, restarts, maxiter,
             "growth")) for g in todo.values()]  # fmt: skip
    return dict(zip(todo, mapper(search_group, jobs), strict=True))


def _walk_groups(
    scenario: Scenario,
    loop: AttackedLoop,
    start: Sequence[np.ndarray],
    order: Sequence[tuple[int, ...]],
    start_growth: dict[tuple, float],
    ahead: dict[tuple, tuple],
    restarts: int,
    maxiter: int,
    objective: str,
) -> tuple[list[np.ndarray], int]:
    """Search the groups in `order`, each from the gains found so far: the gains and the
    number of cost evaluations. Equal groups (equal _group_key) share one search; with the
    growth objective a group no slower than the worst optimised so far keeps its start gains."""
    gains = list(start)
    solved: dict[tuple, list[np.ndarray]] = {}
    count = 0
    worst = 0.0  # the slowest group optimised so far sets the loop's rate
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
    return gains, count


def _finish(
    scenario: Scenario,
    loop: AttackedLoop,
    start: Sequence[np.ndarray],
    gains: Sequence[np.ndarray],
    count: int,
    objective: str,
) -> RobustDesign:
    """The design's record: the gains rounded to 8 digits (as written to TOML), each group's
    exact growth at them, Theorem 1's rho(A_x), and with the floor objective the exact floors
    at the result and at the start gains."""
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
