"""The fault models beyond the paper's Bernoulli DoS: their scenario keys and frozen configs.

Each model is a list of tables under ``[attack]`` (docs/attacks.md):

- ``[[attack.markov]]``: Gilbert-Elliott loss, one two-state chain per receiver (or link);
- ``[[attack.budget]]``: DoS bounded in duration and frequency (De Persis & Tesi), discrete time;
- ``[[attack.delay]]``:  packets arrive a fixed or a random number of steps late.

Every model reaches its `targets` (receivers; default all followers) or, with
``scope = "link"``, its `links`, within the optional steps [start, stop). This module is the
edge: raw keys are checked here once (msgspec types, testudo/model/schema.py, then the cross-field
rules by hand), and
:func:`retune` checks a live parameter change by the same rules.

This module holds the fault models; the shared reach (testudo.model.attack_reach), the
deceptions (testudo.model.attack_deception), the real-time faults (testudo.model.attack_timing)
and the explicit schedules (testudo.model.attack_schedule) live beside it, and every name of
them is re-exported here, so `from testudo.model.attack_config import X` finds them all.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.attack_deception import DECEPTION_KINDS as DECEPTION_KINDS
from testudo.model.attack_deception import Deception as Deception
from testudo.model.attack_deception import Inject as Inject
from testudo.model.attack_deception import InjectMode as InjectMode
from testudo.model.attack_deception import RawInject as RawInject
from testudo.model.attack_deception import RawReplay as RawReplay
from testudo.model.attack_deception import Replay as Replay
from testudo.model.attack_deception import build_deceptions as build_deceptions
from testudo.model.attack_deception import retune_deception as retune_deception
from testudo.model.attack_reach import NonNeg as NonNeg
from testudo.model.attack_reach import NonNegInt as NonNegInt
from testudo.model.attack_reach import Positive as Positive
from testudo.model.attack_reach import Reach as Reach
from testudo.model.attack_reach import Scope as Scope
from testudo.model.attack_reach import StopStep as StopStep
from testudo.model.attack_reach import Unit as Unit
from testudo.model.attack_reach import _Reach as _Reach
from testudo.model.attack_reach import _reach as _reach
from testudo.model.attack_reach import claim_name
from testudo.model.attack_schedule import RawSchedule as RawSchedule
from testudo.model.attack_schedule import Schedule as Schedule
from testudo.model.attack_schedule import build_schedules as build_schedules
from testudo.model.attack_schedule import longest_burst as longest_burst
from testudo.model.attack_timing import LATENCY_KINDS as LATENCY_KINDS
from testudo.model.attack_timing import MAX_MS as MAX_MS
from testudo.model.attack_timing import LatencyModel as LatencyModel
from testudo.model.attack_timing import Millis as Millis
from testudo.model.attack_timing import PositiveMillis as PositiveMillis
from testudo.model.attack_timing import RawLatency as RawLatency
from testudo.model.attack_timing import RawStall as RawStall
from testudo.model.attack_timing import Stall as Stall
from testudo.model.attack_timing import build_timing as build_timing
from testudo.model.attack_timing import stall_problem as stall_problem
from testudo.model.errors import ScenarioError
from testudo.model.schema import validate

MODEL_KINDS = ("markov", "budget", "delay")


class RawMarkov(_Reach, kw_only=True):
    """The raw [[attack.markov]] table: Gilbert-Elliott loss given by p and r, or by
    mean_loss and mean_burst, with the loss probabilities of the good and bad states."""

    p: Unit | None = None
    r: Unit | None = None
    mean_loss: Annotated[float, Meta(ge=0.0, lt=1.0)] | None = None
    mean_burst: Annotated[float, Meta(ge=1.0)] | None = None
    loss_good: Unit = 0.0
    loss_bad: Unit = 1.0


class RawBudget(_Reach, kw_only=True):
    """The raw [[attack.budget]] table: a DoS bounded in duration (kappa, T) and optionally
    frequency (eta, tau_D), spent greedily or at random with `probability`."""

    kappa: NonNeg
    T: Positive
    eta: NonNeg | None = None
    tau_D: Positive | None = None  # noqa: N815 - De Persis & Tesi's name
    strategy: Literal["greedy", "random"] = "greedy"
    probability: Unit = 0.5


class RawDelay(_Reach, kw_only=True):
    """The raw [[attack.delay]] table: a fixed delay of `steps`, or one drawn on
    0..max_steps from `distribution` (geometric: with `mean`)."""

    steps: NonNegInt | None = None
    max_steps: NonNegInt | None = None
    distribution: Literal["uniform", "geometric"] | None = None
    mean: NonNeg | None = None


@dataclasses.dataclass(frozen=True)
class MarkovLoss:
    """Gilbert-Elliott: good -> bad with p, bad -> good with r per step; a packet is lost
    with loss_good or loss_bad in the state of its step. Chains start good."""

    name: str
    reach: Reach
    p: float
    r: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def bad_share(self) -> float:
        """Stationary probability of the bad state, p / (p + r) (0 when the chain never moves)."""
        return self.p / (self.p + self.r) if self.p + self.r > 0 else 0.0

    @property
    def loss_rate(self) -> float:
        """Stationary loss probability: (r loss_good + p loss_bad) / (p + r)."""
        pi = self.bad_share
        return (1 - pi) * self.loss_good + pi * self.loss_bad

    @property
    def mean_burst(self) -> float | None:
        """Mean run of consecutive lost steps, 1/r, exact when loss_good = 0 and loss_bad = 1."""
        if self.loss_good == 0.0 and self.loss_bad == 1.0 and self.r > 0:
            return 1.0 / self.r
        return None


@dataclasses.dataclass(frozen=True)
class BudgetDoS:
    """In every window [s, t): attacked steps <= kappa + (t - s)/T and onsets (an attacked
    step after one that was not) <= eta + (t - s)/tau_D. "greedy" attacks whenever both
    budgets allow; "random" with `probability` when they allow."""

    name: str
    reach: Reach
    kappa: float
    T: float
    eta: float = math.inf
    tau_D: float = math.inf  # noqa: N815 - De Persis & Tesi's name
    strategy: Literal["greedy", "random"] = "greedy"
    probability: float = 0.5

    @property
    def rate_bound(self) -> float:
        """The long-run share of attacked steps the duration budget allows: min(1, 1/T)."""
        return min(1.0, 1.0 / self.T)


@dataclasses.dataclass(frozen=True)
class DelayModel:
    """Packets arrive tau steps late: fixed (`steps`), uniform on 0..max_steps, or geometric
    on 0, 1, ... with `mean`, capped at max_steps."""

    name: str
    reach: Reach
    distribution: Literal["fixed", "uniform", "geometric"]
    steps: int = 0
    max_steps: int = 0
    mean: float = 0.0

    @property
    def max_delay(self) -> int:
        """The longest delay the model gives, in steps."""
        return self.steps if self.distribution == "fixed" else self.max_steps


FaultModel = MarkovLoss | BudgetDoS | DelayModel


def markov_rates(path: str, key: str, raw: RawMarkov) -> tuple[float, float]:
    """(p, r) from p and r, or from mean_loss and mean_burst (r = 1/mean_burst,
    p = mean_loss r / (1 - mean_loss))."""
    pr, means = (raw.p, raw.r), (raw.mean_loss, raw.mean_burst)
    if None not in pr and means == (None, None):
        return float(raw.p), float(raw.r)  # type: ignore[arg-type]
    if None not in means and pr == (None, None):
        r = 1.0 / raw.mean_burst  # type: ignore[operator]
        p = raw.mean_loss * r / (1.0 - raw.mean_loss)  # type: ignore[operator]
        if p > 1.0:
            raise ScenarioError(
                f"{path}: {key}.mean_loss: {raw.mean_loss} with mean_burst {raw.mean_burst} "
                f"needs p = {p:.3g} > 1"
            )
        return p, r
    raise ScenarioError(f"{path}: {key}: give p and r, or mean_loss and mean_burst")


def _delay(path: str, key: str, raw: RawDelay) -> tuple[str, int, int, float]:
    if raw.distribution is None:
        if raw.steps is None or raw.max_steps is not None or raw.mean is not None:
            raise ScenarioError(
                f"{path}: {key}: give steps, or max_steps with distribution = "
                '"uniform" | "geometric"'
            )
        return "fixed", raw.steps, raw.steps, 0.0
    if raw.steps is not None:
        raise ScenarioError(f"{path}: {key}.steps: not with a distribution (use max_steps)")
    if raw.max_steps is None:
        raise ScenarioError(f"{path}: {key}.max_steps: a distribution needs max_steps")
    if raw.distribution == "geometric":
        if raw.mean is None:
            raise ScenarioError(f"{path}: {key}.mean: a geometric delay needs its mean")
        return "geometric", 0, raw.max_steps, float(raw.mean)
    if raw.mean is not None:
        raise ScenarioError(f"{path}: {key}.mean: a uniform delay has no mean key")
    return "uniform", 0, raw.max_steps, raw.max_steps / 2


def build_models(
    path: str,
    markov: tuple[RawMarkov, ...],
    budget: tuple[RawBudget, ...],
    delay: tuple[RawDelay, ...],
    followers: tuple[int, ...],
    edges: set[tuple[int, int]],
) -> tuple[tuple[MarkovLoss, ...], tuple[BudgetDoS, ...], tuple[DelayModel, ...]]:
    """The validated models of one scenario; ScenarioError names the file and the key."""
    seen: set[str] = set()

    def named(kind: str, i: int, raw: _Reach) -> tuple[str, str, Reach]:
        key = f"attack.{kind}[{i}]"
        name = claim_name(path, key, raw.name or f"{kind}[{i}]", seen)
        return key, name, _reach(path, key, raw, followers, edges)

    ms = []
    for i, m in enumerate(markov):
        key, name, reach = named("markov", i, m)
        p, r = markov_rates(path, key, m)
        ms.append(MarkovLoss(name, reach, p, r, m.loss_good, m.loss_bad))
    bs = []
    for i, b in enumerate(budget):
        key, name, reach = named("budget", i, b)
        # No frequency keys: no frequency bound; tau_D alone allows one burst at the start.
        tau_d = math.inf if b.tau_D is None else b.tau_D
        eta = (math.inf if b.tau_D is None else 1.0) if b.eta is None else b.eta
        bs.append(BudgetDoS(name, reach, b.kappa, b.T, eta, tau_d, b.strategy, b.probability))
    ds = []
    for i, d in enumerate(delay):
        key, name, reach = named("delay", i, d)
        ds.append(DelayModel(name, reach, *_delay(path, key, d)))
    return tuple(ms), tuple(bs), tuple(ds)


_TUNABLE = {
    MarkovLoss: (RawMarkov, ("p", "r", "mean_loss", "mean_burst", "loss_good", "loss_bad")),
    BudgetDoS: (RawBudget, ("kappa", "T", "eta", "tau_D", "strategy", "probability")),
    DelayModel: (RawDelay, ("steps", "max_steps", "mean")),
}


def tunable(model: FaultModel) -> tuple[str, ...]:
    """The parameter names a live command may change on `model`."""
    return _TUNABLE[type(model)][1]


def retune(model: FaultModel, values: dict[str, float | str]) -> FaultModel:
    """`model` with some parameters changed live, checked by the file's rules.

    Raises ValueError with one line naming the key on a bad value or an unknown key.
    """
    keys = _TUNABLE[type(model)][1]
    for k in values:
        if k not in keys:
            raise ValueError(f"{k}: not a parameter of {model.name} (one of {', '.join(keys)})")
    here = f"model {model.name}"
    try:
        if isinstance(model, MarkovLoss):
            if {"mean_loss", "mean_burst"} & values.keys():
                rates = {
                    "mean_loss": values.get("mean_loss", model.bad_share),
                    "mean_burst": values.get("mean_burst", 1.0 / model.r if model.r else 1.0),
                }
            else:
                rates = {"p": values.get("p", model.p), "r": values.get("r", model.r)}
            raw = validate(
                rates
                | {
                    "loss_good": values.get("loss_good", model.loss_good),
                    "loss_bad": values.get("loss_bad", model.loss_bad),
                },
                RawMarkov,
            )
            p, r = markov_rates(here, "set", raw)
            return dataclasses.replace(
                model, p=p, r=r, loss_good=raw.loss_good, loss_bad=raw.loss_bad
            )
        if isinstance(model, BudgetDoS):
            fields = {k: getattr(model, k) for k in keys} | values
            raw_b = validate(fields, RawBudget)
            return dataclasses.replace(model, **{k: getattr(raw_b, k) for k in keys})
        fields = {"steps": model.steps, "max_steps": model.max_steps, "mean": model.mean} | values
        if model.distribution == "fixed":
            raw_d = validate({"steps": fields["steps"]}, RawDelay)
        else:
            mean = fields["mean"] if model.distribution == "geometric" else None
            raw_d = validate(
                {"distribution": model.distribution, "max_steps": fields["max_steps"],
                 "mean": mean},
                RawDelay,
            )  # fmt: skip
        _, steps, max_steps, mean_ = _delay(here, "set", raw_d)
        return dataclasses.replace(model, steps=steps, max_steps=max_steps, mean=mean_)
    except ScenarioError as exc:
        raise ValueError(str(exc).split(": ", 1)[-1]) from None
