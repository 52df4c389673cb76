"""Scenario files: one TOML file describes a whole experiment.

The loader is the edge of the system. It parses the file, checks every key once (types with
msgspec, testudo/model/schema.py, then shapes and the paper's preconditions by hand) and returns a
frozen, typed :class:`Scenario` whose matrices are read-only numpy arrays. Every problem becomes
one :class:`ScenarioError` line naming the file, the key and what is wrong.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import numpy as np
from msgspec import Meta

from testudo.model.attack_config import (
    BudgetDoS,
    DelayModel,
    Inject,
    LatencyModel,
    MarkovLoss,
    RawBudget,
    RawDelay,
    RawInject,
    RawLatency,
    RawMarkov,
    RawReplay,
    RawSchedule,
    RawStall,
    Replay,
    Schedule,
    Stall,
    build_deceptions,
    build_models,
    build_schedules,
    build_timing,
)
from testudo.model.attacker import PluginAttack, RawPlugin, build_plugins
from testudo.model.controller import ControllerSpec, load_controller
from testudo.model.errors import ScenarioError
from testudo.model.hosts_config import (
    Host,
    Partition,
    RawHost,
    RawPartition,
    build_hosts,
    build_partitions,
)
from testudo.model.scenario_toml import data_of, dumps, merge, same
from testudo.model.schema import Table, validate

Compensation = Literal["predict", "hold", "none"]
COMPENSATION_MODES: tuple[str, ...] = get_args(Compensation)  # the one list of them


# ---------------------------------------------------------------------------------------------
# Raw schema (types and unknown keys); cross-field checks follow in `_build`.

Matrix = list[list[float]]
Vector = list[float]
Count = Annotated[int, Meta(ge=1)]
Step = Annotated[int, Meta(ge=0)]


RunMode = Literal["lockstep", "realtime"]
LateRule = Literal["drop", "use"]


class _Run(Table, kw_only=True):
    steps: Count = 200
    dt: Annotated[float, Meta(gt=0)] = 0.1
    seed: Step = 1
    mode: RunMode = "lockstep"
    deadline: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.5  # share of the period (docs/realtime.md)
    late: LateRule = "drop"


class _Dynamics(Table, kw_only=True):
    A: Matrix
    B: Matrix
    C: Matrix
    input_delay: int = 0
    output_delay: int = 0
    Q: Matrix
    R: Matrix
    P0: Matrix | None = None


class _Leader(Table, kw_only=True):
    x0: Vector
    input: Vector | float | None = None  # None: u_0 = 0 (any m); a number: m = 1 only


class _Follower(Table, kw_only=True):
    x0: Vector
    gain: Matrix
    offset: Vector | None = None


class _Topology(Table, kw_only=True):
    edges: list[list[float]]
    figure: str | None = None  # free text: where the topology comes from


class _Window(Table, kw_only=True):
    agents: list[int]
    start: Step
    stop: Count


class _Periodic(Table, kw_only=True):
    agents: list[int] | None = None
    period: Count
    length: Count
    phase: Step = 0


class _Attack(Table, kw_only=True):
    probability: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0
    max_burst: Step = 1
    scope: Literal["receiver", "link"] = "receiver"
    targets: list[int] | None = None
    windows: tuple[_Window, ...] = ()
    periodic: tuple[_Periodic, ...] = ()
    markov: tuple[RawMarkov, ...] = ()
    budget: tuple[RawBudget, ...] = ()
    delay: tuple[RawDelay, ...] = ()
    inject: tuple[RawInject, ...] = ()
    replay: tuple[RawReplay, ...] = ()
    latency: tuple[RawLatency, ...] = ()
    stall: tuple[RawStall, ...] = ()
    schedule: tuple[RawSchedule, ...] = ()
    plugin: tuple[RawPlugin, ...] = ()
    partition: tuple[RawPartition, ...] = ()


class _View(Table, kw_only=True):
    speed_heading: list[int] | None = None
    position: list[int] | None = None
    state_names: list[str] | None = None


class _Protocol(Table, kw_only=True):
    compensation: Compensation = "predict"
    # "file.py:Class" (next to the scenario) or "pkg.mod:Class"; None: the paper's (9)
    controller: str | None = None
    params: dict[str, Any] | None = None  # [protocol.params]: the class's keyword arguments
    detector: Literal["none", "chi2"] = "none"
    false_alarm: Annotated[float, Meta(gt=0.0, lt=1.0)] = 0.01


class _File(Table, kw_only=True):
    name: str | None = None
    description: str | None = None
    run: _Run = _Run()
    dynamics: _Dynamics
    leader: _Leader
    followers: Annotated[list[_Follower], Meta(min_length=1)]
    topology: _Topology
    attack: _Attack | None = None
    view: _View | None = None
    protocol: _Protocol = _Protocol()
    hosts: tuple[RawHost, ...] = ()


# ---------------------------------------------------------------------------------------------
# The frozen model every other module receives.


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """[run]: steps, the period dt (s), the seed; the timing mode, and in real time the
    deadline (a share of the period after each tick) and the rule for a late packet."""

    steps: int
    dt: float
    seed: int
    mode: RunMode = "lockstep"
    deadline: float = 0.5
    late: LateRule = "drop"

    @property
    def realtime(self) -> bool:
        return self.mode == "realtime"


@dataclasses.dataclass(frozen=True, eq=False)
class Dynamics:
    """The shared agent model (1): x(k+1) = A x(k) + B u(k-h1) + w, y(k) = C x(k-h2) + v."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    h1: int
    h2: int
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def l(self) -> int:  # noqa: E743 - the paper's name for the output dimension
        return self.C.shape[0]


@dataclasses.dataclass(frozen=True, eq=False)
class Agent:
    """Agent i: initial state, gain G_i (followers), formation offset f_i (zero for the leader)."""

    id: int
    x0: np.ndarray
    gain: np.ndarray | None
    offset: np.ndarray


@dataclasses.dataclass(frozen=True)
class Edge:
    sender: int
    receiver: int
    weight: float


@dataclasses.dataclass(frozen=True)
class AttackWindow:
    """Receivers in `agents` are attacked at every step in [start, stop), burst bound or not."""

    agents: tuple[int, ...]
    start: int
    stop: int


@dataclasses.dataclass(frozen=True)
class PeriodicAttack:
    """Receivers attacked for `length` steps out of every `period`, starting at `phase`."""

    agents: tuple[int, ...]
    period: int
    length: int
    phase: int


@dataclasses.dataclass(frozen=True)
class AttackConfig:
    probability: float
    max_burst: int
    scope: Literal["receiver", "link"]
    targets: tuple[int, ...]
    windows: tuple[AttackWindow, ...]
    periodic: tuple[PeriodicAttack, ...]
    markov: tuple[MarkovLoss, ...] = ()
    budget: tuple[BudgetDoS, ...] = ()
    delay: tuple[DelayModel, ...] = ()
    inject: tuple[Inject, ...] = ()
    replay: tuple[Replay, ...] = ()
    latency: tuple[LatencyModel, ...] = ()  # real time only
    stall: tuple[Stall, ...] = ()  # real time only
    schedule: tuple[Schedule, ...] = ()  # [[attack.schedule]]: explicit periodic patterns
    plugin: tuple[PluginAttack, ...] = ()  # [[attack.plugin]]: users' attackers

    @property
    def deceptions(self) -> tuple[Inject | Replay, ...]:
        """The deception attacks (testudo.model.attack_config), injections then replays."""
        return (*self.inject, *self.replay)

    @property
    def models(self) -> tuple[MarkovLoss | BudgetDoS | DelayModel, ...]:
        """The fault models beyond Bernoulli, in file order per kind
        (testudo.model.attack_config)."""
        return (*self.markov, *self.budget, *self.delay)

    @property
    def max_delay(self) -> int:
        return max((d.max_delay for d in self.delay), default=0)


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """[protocol] detector: "chi2" tests each packet against its prediction (7)
    (testudo.agents.detector) at nominal false-alarm probability `false_alarm` per packet."""

    kind: Literal["none", "chi2"] = "none"
    false_alarm: float = 0.01


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    kind: Literal["speed_heading", "position"]
    components: tuple[int, int]


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario. Agent 0 is the leader, agents 1..N the followers in file order."""

    name: str
    description: str
    path: str
    text: str
    run: RunConfig
    dynamics: Dynamics
    leader_input: np.ndarray
    agents: tuple[Agent, ...]
    edges: tuple[Edge, ...]
    attack: AttackConfig
    view: ViewConfig | None
    compensation: Compensation
    state_names: tuple[str, ...] | None = None  # [view] state_names, one per component of x
    controller: ControllerSpec | None = None  # [protocol] controller; None: the paper's (9)
    detector: DetectorConfig = dataclasses.field(default_factory=lambda: DetectorConfig())
    hosts: tuple[Host, ...] = ()  # [[hosts]]: honoured by `testudo run --hosts`
    partitions: tuple[Partition, ...] = ()  # [[attack.partition]] (needs hosts)

    @property
    def state_labels(self) -> tuple[str, ...]:
        """A name per state component: [view] state_names, else "x[c]" (plots, tables)."""
        if self.state_names is not None:
            return self.state_names
        return tuple(f"x[{c}]" for c in range(self.dynamics.n))

    @property
    def n_followers(self) -> int:
        return len(self.agents) - 1

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    @property
    def adjacency(self) -> np.ndarray:
        """a_ij for followers (N x N, row i receives from column j), as in (9)."""
        n = self.n_followers
        a = np.zeros((n, n))
        for e in self.edges:
            if e.sender > 0:
                a[e.receiver - 1, e.sender - 1] = e.weight
        return a

    @property
    def leader_weights(self) -> np.ndarray:
        """b_i: the weight with which follower i hears the leader (0 when it does not)."""
        b = np.zeros(self.n_followers)
        for e in self.edges:
            if e.sender == 0:
                b[e.receiver - 1] = e.weight
        return b

    def in_neighbours(self, receiver: int) -> tuple[tuple[int, float], ...]:
        """(sender, weight) pairs that `receiver` listens to, sorted by sender id."""
        return tuple(sorted((e.sender, e.weight) for e in self.edges if e.receiver == receiver))

    def with_overrides(self, *, steps: int | None = None, seed: int | None = None) -> Scenario:
        run = dataclasses.replace(
            self.run,
            steps=self.run.steps if steps is None else steps,
            seed=self.run.seed if seed is None else seed,
        )
        if run.steps < 1:
            raise ScenarioError(f"{self.path}: run.steps: must be at least 1, got {run.steps}")
        _check_span(self.path, run)
        return dataclasses.replace(self, run=run)

    def as_realtime(self) -> Scenario:
        """The scenario in real-time mode (`simulate --realtime`), its deadline and late rule
        as the file gives them."""
        run = dataclasses.replace(self.run, mode="realtime")
        _check_span(self.path, run)
        return dataclasses.replace(self, run=run)

    def dos_only(self) -> Scenario:
        """The scenario less its injections, replays, plug-in attackers and detector: the
        network of the built-in DoS models alone (what the closed forms and the batched
        engine's estimates cover)."""
        attack = dataclasses.replace(self.attack, inject=(), replay=(), plugin=())
        return dataclasses.replace(self, attack=attack, detector=DetectorConfig())

    # -- built and changed from Python: through TOML text, so validated like a file --------

    @classmethod
    def from_arrays(
        cls,
        *,
        A: Any,
        B: Any,
        C: Any,
        Q: Any,
        R: Any,
        leader_x0: Any,
        follower_x0: Any,
        gains: Any,
        edges: Any,
        input_delay: int = 0,
        output_delay: int = 0,
        P0: Any = None,
        leader_input: Any = 0.0,
        offsets: Any = None,
        steps: int = 200,
        dt: float = 0.1,
        seed: int = 1,
        name: str = "from-arrays",
        description: str | None = None,
        attack: dict[str, Any] | None = None,
        protocol: dict[str, Any] | None = None,
        view: dict[str, Any] | None = None,
        path: str | Path | None = None,
    ) -> Scenario:
        """A scenario from numpy arrays, validated like a file (one-line ScenarioError).

        The model (1): x(k+1) = A x(k) + B u(k - input_delay) + w, w ~ N(0, Q), and
        y(k) = C x(k - output_delay) + v, v ~ N(0, R). Agent 0 is the leader (`leader_x0`,
        `leader_input`); follower i (1..N) starts at follower_x0[i-1] with gain gains[i-1]
        (m x n) and formation offset offsets[i-1]. `edges`: (sender, receiver) or (sender,
        receiver, weight) pairs. `attack`, `protocol` and `view` are their TOML tables as
        dictionaries (docs/scenarios.md), e.g. attack={"probability": 0.3, "max_burst": 2}.
        `path` names the scenario in errors (default "<from_arrays>") and anchors a relative
        [protocol] controller file, as a file's own path does.
        """
        x0s = np.asarray(follower_x0, dtype=float)
        followers = [{"x0": x0, "gain": G} for x0, G in zip(x0s, gains, strict=False)]
        if len(followers) != max(len(x0s), len(gains)):
            raise ScenarioError(
                f"<from_arrays>: gains: {len(gains)} gains for {len(x0s)} followers' x0"
            )
        for f, off in zip(followers, [] if offsets is None else offsets, strict=False):
            f["offset"] = off
        data = {
            "name": name,
            "description": description,
            "run": {"steps": steps, "dt": dt, "seed": seed},
            "dynamics": {"A": A, "B": B, "C": C, "input_delay": input_delay,
                         "output_delay": output_delay, "Q": Q, "R": R, "P0": P0},
            "leader": {"x0": leader_x0, "input": leader_input},
            "followers": followers,
            "topology": {"edges": edges},
            "attack": attack,
            "protocol": protocol,
            "view": view,
        }  # fmt: skip
        return parse_scenario(dumps(data), "<from_arrays>" if path is None else str(path))

    def replace(self, **changes: Any) -> Scenario:
        """A copy with TOML keys changed, validated like a file (one-line ScenarioError).

        Each keyword is a top-level key of the file: a dictionary updates that table key by
        key (`attack={"max_burst": 4}` keeps the attack's other keys), None removes it, any
        other value replaces it (`followers=[...]`, `name="x"`).
        """
        data = merge(data_of(self), changes)
        try:  # self.path still anchors a relative controller file
            return parse_scenario(dumps(data), self.path)
        except ScenarioError as exc:
            said = str(exc).removeprefix(f"{self.path}: ")
            raise ScenarioError(f"{self.path} (replaced): {said}") from None

    def to_toml(self) -> str:
        """The scenario as TOML text (comments dropped) that loads back equal to it."""
        text = dumps(data_of(self))
        if not parse_scenario(text, self.path).equals(self):
            raise ScenarioError(
                f"{self.path}: to_toml: this scenario was changed in a way TOML cannot say "
                "(use scenario.replace to change it)"
            )
        return text

    def equals(self, other: object) -> bool:
        """Every field equal (arrays element by element), where it came from aside."""
        return isinstance(other, Scenario) and same(self, other)


NO_ATTACK = AttackConfig(0.0, 0, "receiver", (), (), ())
MAX_REALTIME_S = 1e9  # a real-time run's span, steps x dt: its times are int64 nanoseconds


def _check_span(path: str, run: RunConfig) -> None:
    if run.realtime and not run.steps * run.dt <= MAX_REALTIME_S:
        raise ScenarioError(
            f"{path}: run.dt: a real-time run spans steps x dt = {run.steps * run.dt:.3g} s, "
            f"more than {MAX_REALTIME_S:g} s (its times are int64 nanoseconds)"
        )


# ---------------------------------------------------------------------------------------------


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


def load_scenario(path: str | Path, *, realtime: bool = False) -> Scenario:
    """Read and validate a scenario file (or a shipped scenario's name, see find_scenario);
    raises ScenarioError with one line on any problem. `realtime`: as parse_scenario."""
    p = find_scenario(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{p}: cannot read: {exc}") from None
    return parse_scenario(text, str(p), realtime=realtime)


def parse_scenario(
    text: str,
    path: str = "<scenario>",
    *,
    controller_source: str | None = None,
    realtime: bool = False,
    attacker_sources: Mapping[str, str] | None = None,
) -> Scenario:
    """Validate scenario TOML text; `path` names it in error messages (and anchors a relative
    [protocol] controller file). `controller_source`: that file's text, when the scenario
    came over the network (testudo.network.role) and the file may not exist here;
    `attacker_sources` the same for its [[attack.plugin]] files (ref -> text).
    `realtime`: run.mode = "realtime" whatever the file says (`--realtime` on the command
    line), applied before the file is validated, so that a lockstep file's real-time
    faults ([[attack.latency]], [[attack.stall]]) are accepted; the text stays the file's."""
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
    return _build(raw, text, path, controller_source, attacker_sources)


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


def _build(
    raw: _File,
    text: str,
    path: str,
    controller_source: str | None = None,
    attacker_sources: Mapping[str, str] | None = None,
) -> Scenario:
    d = raw.dynamics
    A = _matrix(path, "dynamics.A", d.A, (None, None))
    n = A.shape[0]
    if A.shape[1] != n:
        raise ScenarioError(f"{path}: dynamics.A: must be square, got {A.shape[0]}x{A.shape[1]}")
    B = _matrix(path, "dynamics.B", d.B, (n, None))
    C = _matrix(path, "dynamics.C", d.C, (None, n))
    m, l = B.shape[1], C.shape[0]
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
    dyn = Dynamics(_ro(A), _ro(B), _ro(C), d.input_delay, d.output_delay, _ro(Q), _ro(R), _ro(P0))

    u0 = (
        np.zeros(m)
        if raw.leader.input is None
        else _vector(path, "leader.input", raw.leader.input, m)
    )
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
    _check_span(path, run)
    hosts = build_hosts(path, raw.hosts, ids)
    partitions = build_partitions(path, raw.attack.partition if raw.attack else (), hosts,
                                  run.dt)  # fmt: skip
    view = _view(path, raw.view, n)
    state_names = _state_names(path, raw.view, n)
    name = raw.name or Path(path).stem
    del ids
    controller = _controller(path, raw.protocol, controller_source)
    return Scenario(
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
    schedule = build_schedules(path, raw.schedule, followers, raw.max_burst)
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
