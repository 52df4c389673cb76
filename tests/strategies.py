"""Hypothesis strategies of VALID scenarios: every file drawn here loads without a ScenarioError.

The space (docs/conformance.md):

- the plant (1): n in 1..4 states, m in 1..n inputs, l in 1..n outputs; A stable
  (rho in [0.3, 0.98]), marginal (rho = 1: an eigenvalue +-1 or a rotation of radius 1) or
  unstable (rho in (1, 1.2]); input delay h1 and output delay h2 in 0..5, each 0 in a quarter
  of the draws or more; Q positive semidefinite (zero entries too), R positive definite, P0
  given or not;
- the fleet: 1..8 followers; a spanning tree from the leader, with or without extra edges
  that close cycles, weights 1 or drawn; gains from zero to large; formation offsets where A
  has the eigenvalue 1 (the only place (A - I) f = 0 has a non-zero solution);
- the network: no attack, or any mix of the Bernoulli DoS (receiver or link scope, targets),
  windows, periodic attacks, Gilbert-Elliott chains, budget DoS, delays, injections,
  replays and the shipped plug-in attackers (BernoulliAgain, InnovationJammer that sees the
  packets, LeaderCut; their own max_burst and duration budget or not);
- the protocol: each compensation mode, the chi-square detector on or off.

A is built exactly: blocks (a real eigenvalue, or r [[c, -s], [s, c]] with (c, s) from a
Pythagorean triple, so |eig| = r to rounding) on the diagonal, random entries above them, then
a permutation similarity (which moves no number). So "rho = 1" is 1, not 1 +- 1e-4.

Use:

    from strategies import Space, scenario_texts, scenarios

    @given(scenarios(Space(max_followers=4, attacks=True)))
    def test_something(sc): ...

`scenario_dicts` gives the file as a dict (to mutate it), `to_toml` turns one into text.
Every number is written with repr, so the text holds exactly the floats that were drawn.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import tomlkit
from hypothesis import strategies as st

from testudo.model.scenario import COMPENSATION_MODES, Scenario, parse_scenario

GENERATED = "generated.toml"  # the path generated scenarios are parsed under
TRIPLES = ((0.6, 0.8), (0.8, 0.6), (0.28, 0.96), (0.96, 0.28), (0.0, 1.0))  # c^2 + s^2 = 1
ATTACK_KINDS = (
    "bernoulli", "windows", "periodic", "markov", "budget", "delay", "inject", "replay", "plugin",
)  # fmt: skip
DECEPTION_KINDS = ("inject", "replay", "plugin")  # outside the batched engine and leader frame
# The shipped plug-in attackers (scenarios/attackers.py), by module: a generated file has no
# folder of its own.
PLUGINS = ("BernoulliAgain", "InnovationJammer", "LeaderCut")


@dataclasses.dataclass(frozen=True)
class Space:
    """Which part of the space to draw from (the defaults: all of it, short runs).

    Attributes:
        max_n: largest state dimension n.
        max_followers: largest number of followers N.
        max_delay: largest h1 and h2.
        steps: (min, max) of run.steps.
        attacks: True: at least one attack model; False: none; None: either.
        cycles: True: the graph has a cycle; False: a tree; None: either.
        deception: allow injections, replays, plug-in attackers and the detector (outside
            the batched engine).
        kinds: the attack models that may be drawn (a subset of ATTACK_KINDS).
    """

    max_n: int = 4
    max_followers: int = 8
    max_delay: int = 5
    steps: tuple[int, int] = (5, 40)
    attacks: bool | None = None
    cycles: bool | None = None
    deception: bool = True
    kinds: tuple[str, ...] = ATTACK_KINDS


def _num(draw, lo: float, hi: float, digits: int = 3) -> float:
    """A float in [lo, hi] with a few decimals (readable files; the text is exact anyway)."""
    return round(draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False)), digits)


def _matrix(draw, rows: int, cols: int, lo: float, hi: float) -> list[list[float]]:
    return [[_num(draw, lo, hi) for _ in range(cols)] for _ in range(rows)]


def _diag(values: list[float]) -> list[list[float]]:
    return [[values[i] if i == j else 0.0 for j in range(len(values))] for i in range(len(values))]


@st.composite
def plants(draw, max_n: int = 4) -> tuple[np.ndarray, str, int | None]:
    """(A, kind, p): A with rho(A) by kind ("stable", "marginal", "unstable"); p the index e_p
    with A e_p = e_p exactly (offsets along it are feasible), or None."""
    n = draw(st.integers(1, max_n))
    kind = draw(st.sampled_from(["stable", "marginal", "unstable"]))
    if kind == "stable":
        rho = _num(draw, 0.3, 0.98)
    else:
        rho = 1.0 if kind == "marginal" else _num(draw, 1.001, 1.2)
    blocks: list[np.ndarray] = []
    unit_first = kind == "marginal" and draw(st.booleans())  # eigenvalue exactly +1, first
    size = 0
    while size < n:
        first = not blocks
        r = rho if first else round(rho * draw(st.floats(0.3, 1.0)), 3)
        if first and unit_first:
            blk = np.array([[1.0]])
        elif n - size >= 2 and draw(st.booleans()):
            c, s = draw(st.sampled_from(TRIPLES))
            blk = r * np.array([[c, -s], [s, c]])
        else:
            blk = np.array([[r * draw(st.sampled_from([1.0, -1.0]))]])
        blocks.append(blk)
        size += blk.shape[0]
    A = np.zeros((n, n))
    at = 0
    for blk in blocks:
        b = blk.shape[0]
        A[at : at + b, at : at + b] = blk
        A[at : at + b, at + b :] = _matrix(draw, b, n - at - b, -0.5, 0.5)
        at += b
    perm = draw(st.permutations(list(range(n))))
    P = np.eye(n)[perm]  # P A P^T only moves entries
    A = P @ A @ P.T
    p = int(np.flatnonzero(P[:, 0])[0]) if unit_first else None
    return A, kind, p


def _edges(draw, followers: int, cycles: bool | None) -> list[list[float]]:
    parents = [draw(st.integers(0, i - 1)) for i in range(1, followers + 1)]
    edges = {(p, i) for i, p in enumerate(parents, start=1)}
    extra = [(s, r) for s in range(followers + 1) for r in range(1, followers + 1)]
    extra = [e for e in extra if e[0] != e[1] and e not in edges]
    if cycles is None:
        cycles = draw(st.booleans())
    back = [(s, r) for s, r in extra if s > r]  # from a later follower back: closes a cycle
    if cycles and back:
        edges.add(draw(st.sampled_from(back)))
        edges.update(draw(st.lists(st.sampled_from(extra), max_size=3)))
    weighted = draw(st.booleans())
    out = []
    for s, r in sorted(edges, key=lambda e: (e[1], e[0])):
        out.append([s, r, _num(draw, 0.2, 2.0)] if weighted else [s, r])
    return out


def _window(draw, steps: int) -> tuple[int, int | None]:
    start = draw(st.integers(0, max(0, steps - 2)))
    stop = draw(st.one_of(st.none(), st.integers(start + 1, steps + 5)))
    return start, stop


def _reach(draw, followers: list[int], links: list[tuple[int, int]]) -> dict[str, Any]:
    """A model's `targets`, or `scope = "link"` with `links`, and maybe a [start, stop)."""
    out: dict[str, Any] = {}
    if draw(st.booleans()):
        out["scope"] = "link"
        out["links"] = [list(e) for e in draw(st.lists(st.sampled_from(links), min_size=1,
                                                        max_size=3, unique=True))]  # fmt: skip
    elif draw(st.booleans()):
        out["targets"] = draw(st.lists(st.sampled_from(followers), min_size=1, unique=True))
    return out


def _timed(draw, out: dict[str, Any], steps: int) -> dict[str, Any]:
    if draw(st.booleans()):
        start, stop = _window(draw, steps)
        out["start"] = start
        if stop is not None:
            out["stop"] = stop
    return out


def _attack(draw, space: Space, n: int, followers: list[int], edges: list) -> dict | None:
    kinds = [k for k in space.kinds if space.deception or k not in DECEPTION_KINDS]
    if space.attacks is False or not kinds:
        return None
    count = draw(st.sampled_from([1, 1, 2, 3] if space.attacks else [0, 1, 1, 2, 3]))
    chosen = draw(st.lists(st.sampled_from(kinds), min_size=count, max_size=count, unique=True))
    if not chosen:
        return None
    steps = space.steps[1]
    links = [(int(e[0]), int(e[1])) for e in edges]
    att: dict[str, Any] = {}
    if "bernoulli" in chosen:
        att["probability"] = _num(draw, 0.0, 1.0, 2)
        att["max_burst"] = draw(st.integers(0, 4))
        if draw(st.booleans()):
            att["scope"] = "link"
        if draw(st.booleans()):
            att["targets"] = draw(st.lists(st.sampled_from(followers), min_size=1, unique=True))
    if "windows" in chosen:
        att["windows"] = []
        for _ in range(draw(st.integers(1, 2))):
            start = draw(st.integers(0, steps - 1))
            agents = draw(st.lists(st.sampled_from(followers), min_size=1, unique=True))
            stop = draw(st.integers(start + 1, steps + 3))
            att["windows"].append({"agents": agents, "start": start, "stop": stop})
    if "periodic" in chosen:
        period = draw(st.integers(1, 10))
        per = {"period": period, "length": draw(st.integers(1, period))}
        per["phase"] = draw(st.integers(0, 12))
        if draw(st.booleans()):
            per["agents"] = draw(st.lists(st.sampled_from(followers), min_size=1, unique=True))
        att["periodic"] = [per]
    if "markov" in chosen:
        m = _timed(draw, _reach(draw, followers, links), steps)
        if draw(st.booleans()):
            m["p"], m["r"] = _num(draw, 0.0, 1.0, 2), _num(draw, 0.0, 1.0, 2)
        else:  # p = mean_loss r / (1 - mean_loss) <= 1
            burst = _num(draw, 1.0, 6.0, 2)
            m["mean_burst"] = burst
            m["mean_loss"] = _num(draw, 0.0, min(0.95, burst / (1 + burst)) - 0.01, 2)
        if draw(st.booleans()):
            m["loss_good"], m["loss_bad"] = _num(draw, 0.0, 0.3, 2), _num(draw, 0.5, 1.0, 2)
        att["markov"] = [m]
    if "budget" in chosen:
        b = _timed(draw, _reach(draw, followers, links), steps)
        b["kappa"], b["T"] = _num(draw, 0.0, 5.0, 1), _num(draw, 0.5, 8.0, 1)
        if draw(st.booleans()):
            b["eta"], b["tau_D"] = _num(draw, 0.0, 3.0, 1), _num(draw, 1.0, 20.0, 1)
        if draw(st.booleans()):
            b["strategy"], b["probability"] = "random", _num(draw, 0.0, 1.0, 2)
        att["budget"] = [b]
    if "delay" in chosen:
        d = _timed(draw, _reach(draw, followers, links), steps)
        law = draw(st.sampled_from(["fixed", "uniform", "geometric"]))
        if law == "fixed":
            d["steps"] = draw(st.integers(0, 4))
        else:
            d["distribution"], d["max_steps"] = law, draw(st.integers(0, 4))
            if law == "geometric":
                d["mean"] = _num(draw, 0.0, 3.0, 2)
        att["delay"] = [d]
    if "inject" in chosen:
        inj: dict[str, Any] = {}
        how = draw(st.sampled_from(["all", "targets", "senders", "link"]))
        if how == "targets":
            inj["targets"] = draw(st.lists(st.sampled_from(followers), min_size=1, unique=True))
        elif how == "senders":  # a sender that sends to some follower (every edge's sender)
            inj["senders"] = [draw(st.sampled_from(sorted({s for s, _ in links})))]
        elif how == "link":
            inj["scope"], inj["links"] = "link", [list(draw(st.sampled_from(links)))]
        inj = _timed(draw, inj, steps)
        inj["mode"] = draw(st.sampled_from(["offset", "ramp", "scale", "noise"]))
        lo = 0.0 if inj["mode"] == "noise" else -1.0
        inj["value"] = [_num(draw, lo, 1.0) for _ in range(n)]
        inj["probability"] = _num(draw, 0.0, 1.0, 2)
        att["inject"] = [inj]
    if "replay" in chosen:
        s, r = draw(st.sampled_from(links))
        c0 = draw(st.integers(0, 5))
        c1 = draw(st.integers(c0 + 1, c0 + 6))
        start = draw(st.integers(c1, c1 + 10))
        rep: dict[str, Any] = {"senders": [s], "capture": [c0, c1], "start": start}
        if draw(st.booleans()):
            rep["targets"] = [r]
        if draw(st.booleans()):
            rep["stop"] = draw(st.integers(start + 1, start + 20))
        att["replay"] = [rep]
    if "plugin" in chosen:
        cls = draw(st.sampled_from(PLUGINS))
        p = _timed(draw, _reach(draw, followers, links), steps)
        p["attacker"] = f"testudo.scenarios.attackers:{cls}"
        if cls == "InnovationJammer":
            p["sees"] = "packets"
            p["params"] = {"threshold": _num(draw, 0.0, 1.0, 2)}
        elif cls == "BernoulliAgain":
            p["params"] = {"probability": _num(draw, 0.0, 1.0, 2)}
        if draw(st.booleans()):
            p["max_burst"] = draw(st.integers(0, 4))
        if draw(st.booleans()):
            p["budget"] = {"kappa": _num(draw, 0.0, 5.0, 1), "T": _num(draw, 0.5, 8.0, 1)}
        att["plugin"] = [p]
    return att


@st.composite
def scenario_dicts(draw, space: Space = Space()) -> dict[str, Any]:
    """A valid scenario file as a dict (the TOML's tables and keys)."""
    A, kind, unit = draw(plants(space.max_n))
    n = A.shape[0]
    m = draw(st.integers(1, n))
    l = draw(st.integers(1, n))
    h1 = draw(st.integers(0, space.max_delay))  # hypothesis draws 0 often by itself
    h2 = draw(st.integers(0, space.max_delay))
    N = draw(st.integers(2 if space.cycles else 1, space.max_followers))  # a cycle needs two
    dyn: dict[str, Any] = {
        "A": A.tolist(),
        "B": _matrix(draw, n, m, -1.0, 1.0),
        "C": _matrix(draw, l, n, -1.0, 1.0),
        "input_delay": h1,
        "output_delay": h2,
        "Q": _diag([draw(st.sampled_from([0.0, 1e-4, 1e-3, 1e-2])) for _ in range(n)]),
        "R": _diag([draw(st.sampled_from([1e-4, 1e-3, 1e-2])) for _ in range(l)]),
    }
    if draw(st.booleans()):
        dyn["P0"] = _diag([draw(st.sampled_from([0.0, 1e-3, 1e-1])) for _ in range(n)])
    leader: dict[str, Any] = {"x0": [_num(draw, -2.0, 2.0) for _ in range(n)]}
    if draw(st.booleans()):
        u0 = [_num(draw, -0.5, 0.5) for _ in range(m)]
        leader["input"] = u0[0] if m == 1 and draw(st.booleans()) else u0
    scale = draw(st.sampled_from([0.0, 0.05, 0.3, 1.0]))
    followers = []
    for _ in range(N):
        f: dict[str, Any] = {
            "x0": [_num(draw, -2.0, 2.0) for _ in range(n)],
            "gain": [[round(scale * g, 4) for g in row] for row in _matrix(draw, m, n, -1, 1)],
        }
        if unit is not None and draw(st.booleans()):
            f["offset"] = [_num(draw, -1.0, 1.0) if c == unit else 0.0 for c in range(n)]
        followers.append(f)
    edges = _edges(draw, N, space.cycles)
    ids = list(range(1, N + 1))
    out: dict[str, Any] = {
        "name": f"generated-{kind}",
        "run": {
            "steps": draw(st.integers(*space.steps)),
            "dt": 0.1,
            "seed": draw(st.integers(0, 2**16)),
        },
        "dynamics": dyn,
        "leader": leader,
        "followers": followers,
        "topology": {"edges": edges},
        "protocol": {"compensation": draw(st.sampled_from(COMPENSATION_MODES))},
    }
    if space.deception and draw(st.sampled_from(["none", "none", "chi2"])) == "chi2":
        out["protocol"]["detector"] = "chi2"
        out["protocol"]["false_alarm"] = draw(st.sampled_from([0.01, 0.05, 0.2]))
    attack = _attack(draw, space, n, ids, edges)
    if attack is not None:
        out["attack"] = attack
    return out


def to_toml(d: dict[str, Any]) -> str:
    """The TOML text of a scenario dict (floats by repr: exact)."""
    return tomlkit.dumps(d)


def scenario_texts(space: Space = Space()) -> st.SearchStrategy[str]:
    """Valid scenario files as TOML text."""
    return scenario_dicts(space).map(to_toml)


def scenarios(space: Space = Space()) -> st.SearchStrategy[Scenario]:
    """Valid scenarios, loaded (parse_scenario of the text, under the path GENERATED)."""
    return scenario_texts(space).map(lambda text: parse_scenario(text, GENERATED))
