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
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.errors import ScenarioError
from testudo.model.schema import Table, validate

Scope = Literal["receiver", "link"]
MODEL_KINDS = ("markov", "budget", "delay")


Unit = Annotated[float, Meta(ge=0.0, le=1.0)]  # a probability
NonNegInt = Annotated[int, Meta(ge=0)]
NonNeg = Annotated[float, Meta(ge=0.0)]
Positive = Annotated[float, Meta(gt=0.0)]
StopStep = Annotated[int, Meta(ge=1)]


class _Reach(Table, kw_only=True):
    name: str | None = None
    scope: Scope = "receiver"
    targets: list[int] | None = None
    links: list[list[int]] | None = None
    start: NonNegInt = 0
    stop: StopStep | None = None


class RawMarkov(_Reach, kw_only=True):
    p: Unit | None = None
    r: Unit | None = None
    mean_loss: Annotated[float, Meta(ge=0.0, lt=1.0)] | None = None
    mean_burst: Annotated[float, Meta(ge=1.0)] | None = None
    loss_good: Unit = 0.0
    loss_bad: Unit = 1.0


class RawBudget(_Reach, kw_only=True):
    kappa: NonNeg
    T: Positive
    eta: NonNeg | None = None
    tau_D: Positive | None = None  # noqa: N815 - De Persis & Tesi's name
    strategy: Literal["greedy", "random"] = "greedy"
    probability: Unit = 0.5


class RawDelay(_Reach, kw_only=True):
    steps: NonNegInt | None = None
    max_steps: NonNegInt | None = None
    distribution: Literal["uniform", "geometric"] | None = None
    mean: NonNeg | None = None


@dataclasses.dataclass(frozen=True)
class Reach:
    """Who a model attacks and when: receivers (`targets`) or directed `links`, steps
    [start, stop) (stop None: to the end)."""

    scope: Scope
    targets: tuple[int, ...]
    links: tuple[tuple[int, int], ...]
    start: int
    stop: int | None

    def active(self, step: int) -> bool:
        return self.start <= step and (self.stop is None or step < self.stop)

    @property
    def units(self) -> tuple:
        """The model's chains: receiver ids, or (sender, receiver) pairs."""
        return self.targets if self.scope == "receiver" else self.links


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
        return self.steps if self.distribution == "fixed" else self.max_steps


FaultModel = MarkovLoss | BudgetDoS | DelayModel


def _reach(path: str, key: str, raw: _Reach, followers: tuple[int, ...], edges: set) -> Reach:
    if raw.stop is not None and raw.stop <= raw.start:
        raise ScenarioError(f"{path}: {key}.stop: must be after start ({raw.start})")
    if raw.scope == "receiver":
        if raw.links is not None:
            raise ScenarioError(f'{path}: {key}.links: needs scope = "link"')
        targets = followers if raw.targets is None else tuple(sorted(set(raw.targets)))
        for a in targets:
            if a not in followers:
                raise ScenarioError(
                    f"{path}: {key}.targets: {a} is not a follower id "
                    f"(receivers are 1..{len(followers)})"
                )
        return Reach("receiver", targets, (), raw.start, raw.stop)
    if raw.targets is not None:
        raise ScenarioError(f'{path}: {key}.targets: scope "link" takes links, not targets')
    if not raw.links:
        raise ScenarioError(f'{path}: {key}.links: scope "link" needs links = [[s, r], ...]')
    links = []
    for pair in raw.links:
        if len(pair) != 2 or tuple(pair) not in edges:
            raise ScenarioError(f"{path}: {key}.links: {pair} is not an edge of topology.edges")
        links.append((pair[0], pair[1]))
    return Reach("link", (), tuple(sorted(set(links))), raw.start, raw.stop)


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
        name = raw.name or f"{kind}[{i}]"
        if name in seen or name in ("bernoulli", "schedule", "forced"):
            raise ScenarioError(f"{path}: {key}.name: {name!r} is taken by another model")
        seen.add(name)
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


# ---------------------------------------------------------------------------------------------
# Deception: packets changed or replayed in flight (docs/attacks.md, "Deception").

DECEPTION_KINDS = ("inject", "replay")
InjectMode = Literal["offset", "ramp", "scale", "noise"]


class RawInject(_Reach, kw_only=True):
    senders: list[int] | None = None
    probability: Unit = 1.0
    mode: InjectMode = "offset"
    value: list[float]


class RawReplay(Table, kw_only=True):
    name: str | None = None
    senders: Annotated[list[int], Meta(min_length=1)]
    targets: list[int] | None = None
    capture: Annotated[list[int], Meta(min_length=2, max_length=2)]
    start: NonNegInt
    stop: StopStep | None = None


@dataclasses.dataclass(frozen=True)
class Inject:
    """False-data injection on the packets of `edges` (sender, receiver) in [start, stop):
    each packet with `probability`, x^ changed by `mode` with the n-vector `value`:
    offset x^ + value, ramp x^ + value (k - start), scale x^ * value, noise x^ + N(0, diag value).
    """

    name: str
    edges: tuple[tuple[int, int], ...]
    start: int
    stop: int | None
    probability: float
    mode: InjectMode
    value: tuple[float, ...]

    def active(self, step: int) -> bool:
        return self.start <= step and (self.stop is None or step < self.stop)


@dataclasses.dataclass(frozen=True)
class Replay:
    """Replay: the packets `senders` sent in steps [capture_start, capture_stop) are
    delivered on `edges` from step `start` to `stop` instead of the live ones, in order and
    looping, each stamped with the current step."""

    name: str
    edges: tuple[tuple[int, int], ...]
    capture_start: int
    capture_stop: int
    start: int
    stop: int | None

    def active(self, step: int) -> bool:
        return self.start <= step and (self.stop is None or step < self.stop)


Deception = Inject | Replay


def build_deceptions(
    path: str,
    inject: tuple[RawInject, ...],
    replay: tuple[RawReplay, ...],
    followers: tuple[int, ...],
    edges: set[tuple[int, int]],
    n: int,
    taken: set[str],
) -> tuple[tuple[Inject, ...], tuple[Replay, ...]]:
    """The validated deception attacks; ScenarioError names the file and the key.

    `taken`: the fault models' names (a name is one model's, whatever its kind)."""
    seen = set(taken) | {"bernoulli", "schedule", "forced"}
    agents = (0, *followers)

    def name_of(kind: str, i: int, name: str | None) -> tuple[str, str]:
        key = f"attack.{kind}[{i}]"
        got = name or f"{kind}[{i}]"
        if got in seen:
            raise ScenarioError(f"{path}: {key}.name: {got!r} is taken by another model")
        seen.add(got)
        return key, got

    def senders_of(key: str, ids: list[int]) -> set[int]:
        for a in ids:
            if a not in agents:
                raise ScenarioError(
                    f"{path}: {key}.senders: {a} is not an agent id (0..{len(followers)})"
                )
        return set(ids)

    injects = []
    for i, raw in enumerate(inject):
        key, name = name_of("inject", i, raw.name)
        reach = _reach(path, key, raw, followers, edges)
        if len(raw.value) != n:
            raise ScenarioError(
                f"{path}: {key}.value: expected {n} numbers (one per state), got {len(raw.value)}"
            )
        if raw.mode == "noise" and any(v < 0 for v in raw.value):
            raise ScenarioError(f"{path}: {key}.value: noise variances must be >= 0")
        chosen = _reached_edges(path, key, raw, reach, followers, edges)
        injects.append(
            Inject(name, chosen, reach.start, reach.stop, raw.probability, raw.mode,
                   tuple(float(v) for v in raw.value))
        )  # fmt: skip
    replays = []
    for i, raw in enumerate(replay):
        key, name = name_of("replay", i, raw.name)
        c0, c1 = raw.capture
        if c0 < 0 or c1 <= c0:
            raise ScenarioError(f"{path}: {key}.capture: [{c0}, {c1}) is empty")
        if c1 > raw.start:
            raise ScenarioError(
                f"{path}: {key}.capture: [{c0}, {c1}) must end by start ({raw.start})"
            )
        if raw.stop is not None and raw.stop <= raw.start:
            raise ScenarioError(f"{path}: {key}.stop: must be after start ({raw.start})")
        src = senders_of(key, raw.senders)
        chosen = {e for e in edges if e[0] in src}
        if raw.targets is not None:
            for a in raw.targets:
                if not any(e[1] == a for e in chosen):
                    raise ScenarioError(
                        f"{path}: {key}.targets: {a} hears none of the senders {sorted(src)}"
                    )
            chosen = {e for e in chosen if e[1] in raw.targets}
        if not chosen:
            raise ScenarioError(f"{path}: {key}.senders: {sorted(src)} send to no follower")
        replays.append(
            Replay(name, tuple(sorted(chosen, key=lambda e: (e[1], e[0]))), c0, c1, raw.start,
                   raw.stop)
        )  # fmt: skip
    return tuple(injects), tuple(replays)


def retune_deception(model: Deception, values: dict[str, float | str]) -> Deception:
    """`model` with `probability`, `start` or `stop` changed live, or (inject) value[c] = v
    as key `value[c]`; ValueError with one line naming the key."""
    out = model
    for k, v in values.items():
        if k == "probability" and isinstance(model, Inject):
            p = float(v)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"probability: {v!r} is not in [0, 1]")
            out = dataclasses.replace(out, probability=p)
        elif k.startswith("value[") and k.endswith("]") and isinstance(model, Inject):
            c = k[6:-1]
            if not c.isdecimal() or int(c) >= len(model.value):
                raise ValueError(f"{k}: no such component (value has {len(model.value)})")
            vals = list(out.value)  # type: ignore[union-attr]
            vals[int(c)] = float(v)
            out = dataclasses.replace(out, value=tuple(vals))
        else:
            keys = "probability, value[c]" if isinstance(model, Inject) else "none"
            raise ValueError(f"{k}: not a live parameter of {model.name} ({keys})")
    return out


# ---------------------------------------------------------------------------------------------
# Real-time faults (docs/realtime.md): a wall-clock delay on packets, a frozen agent process.

LATENCY_KINDS = ("fixed", "uniform", "exponential", "lognormal")


MAX_MS = 1e9  # ~11.6 days: any longer is "never" for a run, and keeps the ns in int64
Millis = Annotated[float, Meta(ge=0.0, le=MAX_MS)]
PositiveMillis = Annotated[float, Meta(gt=0.0, le=MAX_MS)]


class RawLatency(_Reach, kw_only=True):
    senders: list[int] | None = None
    ms: Millis | None = None
    distribution: Literal["uniform", "exponential", "lognormal"] | None = None
    max_ms: PositiveMillis | None = None
    mean_ms: PositiveMillis | None = None
    sigma: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.5  # lognormal: the sd of ln(latency)


class RawStall(Table, kw_only=True):
    agent: int
    step: NonNegInt
    ms: PositiveMillis


@dataclasses.dataclass(frozen=True)
class LatencyModel:
    """A wall-clock delay on the packets of `edges` (sender, receiver) sent in steps
    [start, stop): `ms` fixed, uniform on [0, max_ms], exponential with `mean_ms`, or
    lognormal with `mean_ms` and log-standard-deviation `sigma` (so ln L ~ N(mu, sigma^2)
    with mu = ln(mean_ms) - sigma^2 / 2)."""

    name: str
    edges: tuple[tuple[int, int], ...]
    start: int
    stop: int | None
    distribution: Literal["fixed", "uniform", "exponential", "lognormal"]
    ms: float = 0.0
    max_ms: float = 0.0
    mean_ms: float = 0.0
    sigma: float = 0.5

    def active(self, step: int) -> bool:
        return self.start <= step and (self.stop is None or step < self.stop)

    @property
    def mean(self) -> float:
        """E[latency] in ms."""
        return {"fixed": self.ms, "uniform": self.max_ms / 2}.get(self.distribution, self.mean_ms)


@dataclasses.dataclass(frozen=True)
class Stall:
    """Agent `agent`'s process frozen for `ms` milliseconds from the tick of step `step`."""

    agent: int
    step: int
    ms: float


def _latency(path: str, key: str, raw: RawLatency) -> dict:
    dist = raw.distribution
    if dist is None:
        if raw.ms is None or raw.max_ms is not None or raw.mean_ms is not None:
            raise ScenarioError(
                f'{path}: {key}: give ms, or a distribution ("uniform" with max_ms, '
                '"exponential" or "lognormal" with mean_ms)'
            )
        return {"distribution": "fixed", "ms": float(raw.ms)}
    if raw.ms is not None:
        raise ScenarioError(f"{path}: {key}.ms: not with a distribution")
    if dist == "uniform":
        if raw.max_ms is None or raw.mean_ms is not None:
            raise ScenarioError(f"{path}: {key}.max_ms: uniform latency needs max_ms, not mean_ms")
        return {"distribution": dist, "max_ms": float(raw.max_ms)}
    if raw.mean_ms is None or raw.max_ms is not None:
        raise ScenarioError(f"{path}: {key}.mean_ms: {dist} latency needs mean_ms, not max_ms")
    return {"distribution": dist, "mean_ms": float(raw.mean_ms), "sigma": float(raw.sigma)}


def _reached_edges(
    path: str,
    key: str,
    raw: RawInject | RawLatency,
    reach: Reach,
    followers: tuple[int, ...],
    edges: set,
) -> tuple[tuple[int, int], ...]:
    """The edges a per-packet model (inject, latency) acts on: its links, or the in-edges of
    its targets, narrowed to its senders; by receiver, then sender."""
    if reach.scope == "link":
        chosen = set(reach.links)
    else:
        pool = reach.targets if raw.targets is not None or raw.senders is None else followers
        chosen = {e for e in edges if e[1] in pool}
    if raw.senders is not None:
        if reach.scope == "link":
            raise ScenarioError(f'{path}: {key}.senders: not with scope = "link"')
        for a in raw.senders:
            if not 0 <= a <= len(followers):
                raise ScenarioError(
                    f"{path}: {key}.senders: {a} is not an agent id (0..{len(followers)})"
                )
        chosen = {e for e in chosen if e[0] in raw.senders}
    if not chosen:
        raise ScenarioError(f"{path}: {key}: reaches no edge of topology.edges")
    return tuple(sorted(chosen, key=lambda e: (e[1], e[0])))


def stall_problem(agents: int, agent: int, ms: float) -> str | None:
    """Why a live Stall(agent, ms) cannot go to a run of `agents` agents (None: it can), by
    the rules of [[attack.stall]] below: an agent id, and 0 < ms <= MAX_MS."""
    if not 0 <= agent < agents:
        return f"{agent} is not an agent id (0..{agents - 1})"
    if not (math.isfinite(ms) and 0 < ms <= MAX_MS):
        return f"ms must be > 0 and at most {MAX_MS:g}, got {ms:g}"
    return None


def build_timing(
    path: str,
    latency: tuple[RawLatency, ...],
    stall: tuple[RawStall, ...],
    agents: int,
    edges: set[tuple[int, int]],
    taken: set[str],
) -> tuple[tuple[LatencyModel, ...], tuple[Stall, ...]]:
    """The validated real-time faults; ScenarioError names the file and the key. `taken`: the
    names of the other models (a name is one model's)."""
    followers = tuple(range(1, agents))
    seen = set(taken) | {"bernoulli", "schedule", "forced"}
    models = []
    for i, raw in enumerate(latency):
        key = f"attack.latency[{i}]"
        name = raw.name or f"latency[{i}]"
        if name in seen:
            raise ScenarioError(f"{path}: {key}.name: {name!r} is taken by another model")
        seen.add(name)
        reach = _reach(path, key, raw, followers, edges)
        ordered = _reached_edges(path, key, raw, reach, followers, edges)
        models.append(
            LatencyModel(name, ordered, reach.start, reach.stop, **_latency(path, key, raw))
        )
    stalls = []
    for i, raw_s in enumerate(stall):
        key = f"attack.stall[{i}]"
        if not 0 <= raw_s.agent < agents:
            raise ScenarioError(
                f"{path}: {key}.agent: {raw_s.agent} is not an agent id (0..{agents - 1})"
            )
        stalls.append(Stall(raw_s.agent, raw_s.step, float(raw_s.ms)))
    return tuple(models), tuple(stalls)


# ---------------------------------------------------------------------------------------------
# An explicit schedule (docs/worst-case.md): a periodic pattern of attacked steps per receiver,
# the form in which `testudo check --worst-case --write-attack` writes its witness.


class RawSchedule(Table, kw_only=True):
    agents: Annotated[list[int], Meta(min_length=1)]
    period: Annotated[int, Meta(ge=1)]
    steps: list[int]
    start: NonNegInt = 0
    repeat: Annotated[int, Meta(ge=1)] | None = None
    ignore_bound: bool = False


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Receivers `agents` attacked at the steps start + q period + s, s in `steps`, for
    q = 0 .. repeat - 1 (repeat None: for ever)."""

    agents: tuple[int, ...]
    period: int
    steps: frozenset[int]
    start: int
    repeat: int | None
    ignore_bound: bool

    def active(self, step: int) -> bool:
        """The receivers are attacked at `step`."""
        q, s = divmod(step - self.start, self.period)
        return q >= 0 and (self.repeat is None or q < self.repeat) and s in self.steps


def longest_burst(period: int, steps: frozenset[int], repeat: int | None) -> int:
    """The longest run of attacked steps of the pattern played `repeat` times (None: for
    ever; every step attacked then has no end, shown as the length of two periods)."""
    times = 2 if repeat is None or repeat > 1 else 1
    run = best = 0
    for t in range(times * period):
        run = run + 1 if t % period in steps else 0
        best = max(best, run)
    return best


def build_schedules(
    path: str, raw: tuple[RawSchedule, ...], followers: tuple[int, ...], max_burst: int
) -> tuple[Schedule, ...]:
    """The validated [[attack.schedule]] tables; ScenarioError names the file and the key. A
    burst longer than max_burst is refused unless the table says ignore_bound = true."""
    out = []
    for i, r in enumerate(raw):
        key = f"attack.schedule[{i}]"
        for a in r.agents:
            if a not in followers:
                raise ScenarioError(
                    f"{path}: {key}.agents: {a} is not a follower id "
                    f"(receivers are 1..{len(followers)})"
                )
        bad = [s for s in r.steps if not 0 <= s < r.period]
        if bad:
            raise ScenarioError(f"{path}: {key}.steps: {bad[0]} is not in 0..{r.period - 1}")
        steps = frozenset(r.steps)
        burst = longest_burst(r.period, steps, r.repeat)
        if burst > max_burst and not r.ignore_bound:
            raise ScenarioError(
                f"{path}: {key}.steps: a burst of {burst} attacked steps exceeds max_burst = "
                f"{max_burst} (ignore_bound = true allows it)"
            )
        out.append(Schedule(tuple(sorted(set(r.agents))), r.period, steps, r.start, r.repeat,
                            r.ignore_bound))  # fmt: skip
    return tuple(out)
