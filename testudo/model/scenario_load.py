"""The scenario loader: a file found, its TOML validated and built into a Scenario's fields.

The loader is the edge of the system. It checks every key once (types with msgspec,
testudo/model/schema.py and testudo.model.scenario_raw, then shapes and the paper's
preconditions by hand) and hands testudo.model.scenario the fields of a frozen Scenario.
Every problem becomes one ScenarioError line naming the file, the key and what is wrong.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testudo.model.attack_config import (
    build_deceptions,
    build_models,
    build_schedules,
    build_timing,
)
from testudo.model.attacker import build_plugins
from testudo.model.controller import ControllerSpec, load_controller
from testudo.model.errors import ScenarioError
from testudo.model.hosts_config import build_hosts, build_partitions
from testudo.model.scenario_raw import _Attack, _Dynamics, _File, _Protocol, _View
from testudo.model.scenario_types import (
    NO_ATTACK,
    Agent,
    AttackConfig,
    AttackWindow,
    DetectorConfig,
    Dynamics,
    Edge,
    PeriodicAttack,
    RunConfig,
    ViewConfig,
    _ro,
    check_span,
)
from testudo.model.schema import validate


def shipped_dir() -> Path:
    """The folder of the scenarios that ship with testudo (the package testudo.scenarios)."""
    return Path(str(importlib.resources.files("testudo.scenarios")))


def shipped_scenarios() -> list[Path]:
    """Every shipped scenario file, by name."""
    return sorted(shipped_dir().glob("*.toml"))


def find_scenario(name_or_path: str | Path) -> Path:
    """A scenario file: the path if it exists, else the shipped scenario of that name.

    "paper-example-1" and "paper-example-1.toml" both name the shipped file; a path that
    exists always wins over a shipped name.
    """
    p = Path(name_or_path)
    if p.exists():
        return p
    stem = p.name[: -len(".toml")] if p.name.endswith(".toml") else p.name
    if p.parent == Path() and stem:
        shipped = shipped_dir() / f"{stem}.toml"
        if shipped.is_file():
            return shipped
    raise ScenarioError(
        f"{p}: no such scenario file, and no shipped scenario of that name "
        "(`testudo scenarios` lists them)"
    )


def read_file(text: str, path: str, *, realtime: bool = False) -> _File:
    """A scenario's TOML text parsed and its raw tables validated (types, unknown keys).

    Args:
        text: the TOML text.
        path: names it in error messages.
        realtime: run.mode = "realtime" whatever the file says (see parse_scenario).

    Returns:
        The raw tables; ScenarioError (one line) on any problem.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    if realtime and isinstance(data.get("run", {}), dict):
        data.setdefault("run", {})["mode"] = "realtime"
    try:
        raw = validate(data, _File)
    except ValueError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    return raw


def _matrix(path: str, key: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    rows = len(value)
    cols = {len(r) for r in value}
    if rows == 0 or len(cols) != 1 or 0 in cols:
        raise ScenarioError(f"{path}: {key}: expected a non-empty rectangular matrix")
    a = np.array(value, dtype=float)
    want = tuple(s if s is not None else a.shape[i] for i, s in enumerate(shape))
    if a.shape != want:
        raise ScenarioError(
            f"{path}: {key}: expected a {want[0]}x{want[1]} matrix, got {a.shape[0]}x{a.shape[1]}"
        )
    if not np.all(np.isfinite(a)):
        raise ScenarioError(f"{path}: {key}: entries must be finite numbers")
    return a


def _vector(path: str, key: str, value, size: int) -> np.ndarray:
    a = np.atleast_1d(np.array(value, dtype=float))
    if a.ndim != 1 or a.size != size:
        raise ScenarioError(f"{path}: {key}: expected {size} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(f"{path}: {key}: entries must be finite numbers")
    return a


def _covariance(path: str, key: str, value, size: int, *, definite: bool) -> np.ndarray:
    a = _matrix(path, key, value, (size, size))
    if not np.allclose(a, a.T, atol=1e-12, rtol=0):
        raise ScenarioError(f"{path}: {key}: must be symmetric")
    lo = float(np.linalg.eigvalsh(a).min())
    scale = max(1.0, float(np.abs(a).max()))
    if definite and lo <= 1e-12 * scale:
        raise ScenarioError(
            f"{path}: {key}: must be positive definite (smallest eigenvalue {lo:.3g})"
        )
    if lo < -1e-12 * scale:
        raise ScenarioError(
            f"{path}: {key}: must be positive semidefinite (smallest eigenvalue {lo:.3g})"
        )
    return a


def _dynamics(path: str, d: _Dynamics) -> Dynamics:
    """[dynamics]: the plant (1)-(2), its shapes checked, A invertible for (3)-(5)."""
    A = _matrix(path, "dynamics.A", d.A, (None, None))
    n = A.shape[0]
    if A.shape[1] != n:
        raise ScenarioError(f"{path}: dynamics.A: must be square, got {A.shape[0]}x{A.shape[1]}")
    B = _matrix(path, "dynamics.B", d.B, (n, None))
    C = _matrix(path, "dynamics.C", d.C, (None, n))
    l = C.shape[0]  # the paper's name for the output dimension
    if abs(np.linalg.det(A)) < 1e-12 or np.linalg.cond(A) > 1e12:
        raise ScenarioError(
            f"{path}: dynamics.A: is singular; the delay-free transformation (3)-(5) needs A^-1"
        )
    for key, h in (("input_delay", d.input_delay), ("output_delay", d.output_delay)):
        if h < 0:
            raise ScenarioError(f"{path}: dynamics.{key}: must be >= 0, got {h}")
    Q = _covariance(path, "dynamics.Q", d.Q, n, definite=False)
    R = _covariance(path, "dynamics.R", d.R, l, definite=True)
    P0 = (
        _covariance(path, "dynamics.P0", d.P0, n, definite=False)
        if d.P0 is not None
        else 1e-3 * np.eye(n)
    )
    return Dynamics(_ro(A), _ro(B), _ro(C), d.input_delay, d.output_delay, _ro(Q), _ro(R), _ro(P0))


def _agents(path: str, raw: _File, dyn: Dynamics) -> list[Agent]:
    """The leader (agent 0) and the followers in file order, each formation offset feasible."""
    A, n, m = np.asarray(dyn.A), dyn.n, dyn.m
    agents = [Agent(0, _ro(_vector(path, "leader.x0", raw.leader.x0, n)), None, _ro(np.zeros(n)))]
    for i, f in enumerate(raw.followers, start=1):
        key = f"followers[{i - 1}]"
        x0 = _vector(path, f"{key}.x0", f.x0, n)
        gain = _matrix(path, f"{key}.gain", f.gain, (m, n))
        offset = _vector(path, f"{key}.offset", f.offset, n) if f.offset else np.zeros(n)
        # Formation (title): consensus on x_i - f_i needs (A - I) f_i = 0 to hold without input.
        residual = float(np.abs((A - np.eye(n)) @ offset).max())
        if residual > 1e-9 * max(1.0, float(np.abs(offset).max())):
            raise ScenarioError(
                f"{path}: {key}.offset: infeasible formation offset: (A - I) f = "
                f"{np.round((A - np.eye(n)) @ offset, 6).tolist()} is not zero"
            )
        agents.append(Agent(i, _ro(x0), _ro(gain), _ro(offset)))
    return agents


def scenario_fields(
    raw: _File,
    text: str,
    path: str,
    controller_source: str | None = None,
    attacker_sources: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The fields of a Scenario from a validated raw file, every cross-field check applied.

    Args:
        raw: the file's raw tables (read_file).
        text: the file's text, kept in the scenario.
        path: names the file in error messages.
        controller_source: a [protocol] controller file's text (see parse_scenario).
        attacker_sources: the [[attack.plugin]] files' texts, ref -> text.

    Returns:
        The keyword arguments of testudo.model.scenario.Scenario.
    """
    dyn = _dynamics(path, raw.dynamics)
    n, m = dyn.n, dyn.m
    u0 = (
        np.zeros(m)
        if raw.leader.input is None
        else _vector(path, "leader.input", raw.leader.input, m)
    )
    agents = _agents(path, raw, dyn)
    ids = range(len(agents))
    edges = _edges(path, raw.topology.edges, len(agents))
    attack = _attack(path, raw.attack, ids, {(e.sender, e.receiver) for e in edges}, n,
                     attacker_sources)  # fmt: skip
    if raw.run.mode != "realtime" and (attack.latency or attack.stall):
        kind = "latency" if attack.latency else "stall"
        raise ScenarioError(
            f'{path}: attack.{kind}: a real-time fault; it needs run.mode = "realtime" '
            "(lockstep waits for every packet, so no packet is ever late)"
        )
    run = RunConfig(raw.run.steps, raw.run.dt, raw.run.seed, raw.run.mode, raw.run.deadline,
                    raw.run.late)  # fmt: skip
    check_span(path, run)
    hosts = build_hosts(path, raw.hosts, ids)
    partitions = build_partitions(path, raw.attack.partition if raw.attack else (), hosts,
                                  run.dt)  # fmt: skip
    view = _view(path, raw.view, n)
    state_names = _state_names(path, raw.view, n)
    name = raw.name or Path(path).stem
    del ids
    controller = _controller(path, raw.protocol, controller_source)
    return dict(
        name=name,
        description=raw.description or "",
        path=path,
        text=text,
        run=run,
        dynamics=dyn,
        leader_input=_ro(u0),
        agents=tuple(agents),
        edges=edges,
        attack=attack,
        view=view,
        compensation=raw.protocol.compensation,
        detector=DetectorConfig(raw.protocol.detector, raw.protocol.false_alarm),
        state_names=state_names,
        controller=controller,
        hosts=hosts,
        partitions=partitions,
    )


def _controller(path: str, raw: _Protocol, source: str | None) -> ControllerSpec | None:
    if raw.controller is None:
        if raw.params:
            raise ScenarioError(f"{path}: protocol.params: given without protocol.controller")
        return None
    return load_controller(path, raw.controller, raw.params, source=source)


def _edges(path: str, raw_edges: list[list[float]], count: int) -> tuple[Edge, ...]:
    edges: list[Edge] = []
    seen: set[tuple[int, int]] = set()
    for idx, e in enumerate(raw_edges):
        key = f"topology.edges[{idx}]"
        if len(e) not in (2, 3):
            raise ScenarioError(f"{path}: {key}: expected [sender, receiver] or [s, r, weight]")
        s, r = e[0], e[1]
        if not (math.isfinite(s) and math.isfinite(r)) or s != int(s) or r != int(r):
            raise ScenarioError(f"{path}: {key}: agent ids must be integers")
        s, r = int(s), int(r)
        w = float(e[2]) if len(e) == 3 else 1.0
        for who in (s, r):
            if not 0 <= who < count:
                raise ScenarioError(
                    f"{path}: {key}: names agent {who}, but the agents are 0..{count - 1}"
                )
        if s == r:
            raise ScenarioError(f"{path}: {key}: self loop on agent {s}")
        if r == 0:
            raise ScenarioError(f"{path}: {key}: the leader (agent 0) receives nothing")
        if not w > 0 or not np.isfinite(w):
            raise ScenarioError(f"{path}: {key}: weight must be positive, got {w}")
        if (s, r) in seen:
            raise ScenarioError(f"{path}: {key}: duplicate edge {s} -> {r}")
        seen.add((s, r))
        edges.append(Edge(s, r, w))
    # Every follower needs a directed path from the leader, or consensus is impossible.
    reached, todo = {0}, deque([0])
    while todo:
        s = todo.popleft()
        for e in edges:
            if e.sender == s and e.receiver not in reached:
                reached.add(e.receiver)
                todo.append(e.receiver)
    missing = sorted(set(range(count)) - reached)
    if missing:
        raise ScenarioError(
            f"{path}: topology.edges: no path from the leader reaches follower(s) {missing}"
        )
    return tuple(edges)


def _attack(
    path: str,
    raw: _Attack | None,
    ids: range,
    edges: set,
    n: int,
    sources: Mapping[str, str] | None = None,
) -> AttackConfig:
    if raw is None:
        return NO_ATTACK
    followers = tuple(i for i in ids if i > 0)

    def check_ids(key: str, agents: list[int]) -> tuple[int, ...]:
        for a in agents:
            if a not in followers:
                raise ScenarioError(
                    f"{path}: {key}: {a} is not a follower id (receivers are 1..{len(ids) - 1})"
                )
        return tuple(sorted(set(agents)))

    targets = check_ids("attack.targets", raw.targets) if raw.targets is not None else followers
    windows = []
    for i, w in enumerate(raw.windows):
        key = f"attack.windows[{i}]"
        if w.stop <= w.start:
            raise ScenarioError(f"{path}: {key}.stop: must be after start ({w.start})")
        windows.append(AttackWindow(check_ids(f"{key}.agents", w.agents), w.start, w.stop))
    periodic = []
    for i, p in enumerate(raw.periodic):
        key = f"attack.periodic[{i}]"
        if p.length > p.period:
            raise ScenarioError(f"{path}: {key}.length: must not exceed period ({p.period})")
        agents = check_ids(f"{key}.agents", p.agents) if p.agents is not None else followers
        periodic.append(PeriodicAttack(agents, p.period, p.length, p.phase))
    models = build_models(path, raw.markov, raw.budget, raw.delay, followers, edges)
    taken = {m.name for kind in models for m in kind}
    deceive = build_deceptions(path, raw.inject, raw.replay, followers, edges, n, taken)
    taken |= {m.name for kind in deceive for m in kind}
    timing = build_timing(path, raw.latency, raw.stall, len(ids), edges, taken)
    schedule = build_schedules(path, raw.schedule, followers, raw.max_burst, edges)
    taken |= {m.name for kind in timing[:1] for m in kind}
    plugins = build_plugins(path, raw.plugin, followers, edges, raw.max_burst, taken,
                            sources=sources)  # fmt: skip
    return AttackConfig(
        raw.probability, raw.max_burst, raw.scope, targets, tuple(windows), tuple(periodic),
        *models, *deceive, *timing, schedule, plugins,
    )  # fmt: skip


def _state_names(path: str, raw: _View | None, n: int) -> tuple[str, ...] | None:
    if raw is None or raw.state_names is None:
        return None
    got = [s.strip() for s in raw.state_names]
    if len(got) != n:
        raise ScenarioError(
            f"{path}: view.state_names: expected {n} names (one per state), got {len(got)}"
        )
    if not all(got) or len(set(got)) != n:
        raise ScenarioError(f"{path}: view.state_names: names must be non-empty and distinct")
    return tuple(got)


def _view(path: str, raw: _View | None, n: int) -> ViewConfig | None:
    if raw is None or (raw.speed_heading is None and raw.position is None and raw.state_names):
        return None  # no drawing rule given: the default (components 0 and 1)
    if (raw.speed_heading is None) == (raw.position is None):
        raise ScenarioError(f"{path}: view: give exactly one of speed_heading or position")
    kind = "speed_heading" if raw.speed_heading is not None else "position"
    comps = raw.speed_heading if raw.speed_heading is not None else raw.position
    assert comps is not None
    if len(comps) != 2 or len(set(comps)) != 2 or not all(0 <= c < n for c in comps):
        raise ScenarioError(
            f"{path}: view.{kind}: expected two distinct state indices in 0..{n - 1}"
        )
    return ViewConfig(kind, (comps[0], comps[1]))
