"""A scenario file's raw tables: the types and the unknown keys msgspec checks.

testudo.model.scenario_load turns them into the frozen model (testudo.model.scenario_types,
testudo.model.scenario.Scenario) with the cross-field checks by hand.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from msgspec import Meta

from testudo.model.attack_config import (
    RawBudget,
    RawDelay,
    RawInject,
    RawLatency,
    RawMarkov,
    RawReplay,
    RawSchedule,
    RawStall,
)
from testudo.model.attacker import RawPlugin
from testudo.model.hosts_config import RawHost, RawPartition
from testudo.model.schema import Table

Compensation = Literal["predict", "hold", "none"]
COMPENSATION_MODES: tuple[str, ...] = get_args(Compensation)  # the one list of them


# ---------------------------------------------------------------------------------------------
# Raw schema (types and unknown keys); cross-field checks follow in scenario_load.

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
