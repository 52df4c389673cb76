"""Real-time faults: a wall-clock latency on packets ([[attack.latency]]) and a frozen agent
process ([[attack.stall]]), their keys, frozen configs and build (docs/realtime.md;
testudo.model.attack_config re-exports them)."""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.attack_deception import _reached_edges
from testudo.model.attack_reach import NonNegInt, _Reach, _reach, claim_name
from testudo.model.errors import ScenarioError
from testudo.model.schema import Table

# ---------------------------------------------------------------------------------------------
# Real-time faults (docs/realtime.md): a wall-clock delay on packets, a frozen agent process.

LATENCY_KINDS = ("fixed", "uniform", "exponential", "lognormal")


MAX_MS = 1e9  # ~11.6 days: any longer is "never" for a run, and keeps the ns in int64
Millis = Annotated[float, Meta(ge=0.0, le=MAX_MS)]
PositiveMillis = Annotated[float, Meta(gt=0.0, le=MAX_MS)]


class RawLatency(_Reach, kw_only=True):
    """The raw [[attack.latency]] table: a wall-clock delay on the packets of its targets,
    links or senders, fixed (`ms`) or drawn from `distribution`."""

    senders: list[int] | None = None
    ms: Millis | None = None
    distribution: Literal["uniform", "exponential", "lognormal"] | None = None
    max_ms: PositiveMillis | None = None
    mean_ms: PositiveMillis | None = None
    sigma: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.5  # lognormal: the sd of ln(latency)


class RawStall(Table, kw_only=True):
    """The raw [[attack.stall]] table: agent `agent`'s process frozen for `ms` milliseconds
    from the tick of step `step`."""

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
        """Whether the model delays the packets sent at `step` (in [start, stop))."""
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
    seen = set(taken)
    models = []
    for i, raw in enumerate(latency):
        key = f"attack.latency[{i}]"
        name = claim_name(path, key, raw.name or f"latency[{i}]", seen)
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
