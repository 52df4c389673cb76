"""The frozen model of a scenario's parts: the run, the plant, the agents, the edges, the
attacks, the detector and the view; read-only numpy arrays (testudo.model.scenario.Scenario
holds them)."""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from testudo.model.attack_config import (
    BudgetDoS,
    DelayModel,
    Inject,
    LatencyModel,
    MarkovLoss,
    Replay,
    Schedule,
    Stall,
)
from testudo.model.attacker import PluginAttack
from testudo.model.errors import ScenarioError
from testudo.model.scenario_raw import LateRule, RunMode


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
        """Whether the run is timed on the wall clock (mode "realtime"), not in lockstep."""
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
        """The state dimension (A is n x n)."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """The input dimension (B is n x m)."""
        return self.B.shape[1]

    @property
    def l(self) -> int:  # noqa: E743 - the paper's name for the output dimension
        """The output dimension (C is l x n)."""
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
    """A directed edge sender -> receiver of [topology], with its weight (a_ij in (9); b_i on
    an edge from the leader)."""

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
    """[attack]: the paper's Bernoulli DoS (alpha = `probability`, bursts of at most d =
    `max_burst`, per receiver or per link, on `targets`), the explicit windows and periodic
    attacks, and every further attack table ([[attack.markov]], ..., [[attack.plugin]])."""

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
        """The longest delay, in steps, of any [[attack.delay]] model (0 without them)."""
        return max((d.max_delay for d in self.delay), default=0)


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """[protocol] detector: "chi2" tests each packet against its prediction (7)
    (testudo.agents.detector) at nominal false-alarm probability `false_alarm` per packet."""

    kind: Literal["none", "chi2"] = "none"
    false_alarm: float = 0.01


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """[view]: how an agent is drawn in the plane: "speed_heading" integrates a position from
    the two state `components` (speed, heading) with dt; "position" takes them as the
    position."""

    kind: Literal["speed_heading", "position"]
    components: tuple[int, int]


NO_ATTACK = AttackConfig(0.0, 0, "receiver", (), (), ())
MAX_REALTIME_S = 1e9  # a real-time run's span, steps x dt: its times are int64 nanoseconds


def check_span(path: str, run: RunConfig) -> None:
    """A ScenarioError unless a real-time run's span fits its int64 nanosecond times."""
    if run.realtime and not run.steps * run.dt <= MAX_REALTIME_S:
        raise ScenarioError(
            f"{path}: run.dt: a real-time run spans steps x dt = {run.steps * run.dt:.3g} s, "
            f"more than {MAX_REALTIME_S:g} s (its times are int64 nanoseconds)"
        )
