"""An explicit attack schedule, ``[[attack.schedule]]`` (docs/worst-case.md): its keys and config.

A periodic pattern of attacked steps per receiver (``agents``) or, with ``scope = "link"``,
per directed link (``links = [[sender, receiver], ...]``, edges of the topology), from a start
step, for ever or ``repeat`` periods. It is the form in which ``testudo check --worst-case
--write-attack`` writes its witness. Its bursts are checked against the scenario's
``max_burst`` at load; ``ignore_bound = true`` lets a table exceed it, as windows may.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.errors import ScenarioError
from testudo.model.schema import Table


class RawSchedule(Table, kw_only=True):
    """The raw [[attack.schedule]] table: receivers `agents` (or `links`) attacked at
    `steps` of every `period` from `start`, `repeat` periods or for ever."""

    agents: Annotated[list[int], Meta(min_length=1)] | None = None
    scope: Literal["receiver", "link"] = "receiver"
    links: Annotated[list[list[int]], Meta(min_length=1)] | None = None
    period: Annotated[int, Meta(ge=1)]
    steps: list[int]
    start: Annotated[int, Meta(ge=0)] = 0
    repeat: Annotated[int, Meta(ge=1)] | None = None
    ignore_bound: bool = False


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Receivers `agents` (scope "receiver") or directed `links` (sender, receiver) (scope
    "link") attacked at the steps start + q period + s, s in `steps`, for q = 0 .. repeat - 1
    (repeat None: for ever)."""

    agents: tuple[int, ...]
    period: int
    steps: frozenset[int]
    start: int
    repeat: int | None
    ignore_bound: bool
    scope: Literal["receiver", "link"] = "receiver"
    links: tuple[tuple[int, int], ...] = ()

    def active(self, step: int) -> bool:
        """The schedule's units are attacked at `step`."""
        q, s = divmod(step - self.start, self.period)
        return q >= 0 and (self.repeat is None or q < self.repeat) and s in self.steps

    @property
    def receivers(self) -> tuple[int, ...]:
        """The receivers it reaches: its agents, or its links' receivers."""
        if self.scope == "receiver":
            return self.agents
        return tuple(sorted({r for _, r in self.links}))


def schedule_name(index: int) -> str:
    """The live name of the index-th [[attack.schedule]] table (a SwitchModel's model)."""
    return f"schedule[{index}]"


def longest_burst(period: int, steps: frozenset[int], repeat: int | None) -> int:
    """The longest run of attacked steps of the pattern played `repeat` times (None: for
    ever; every step attacked then has no end, shown as the length of two periods)."""
    times = 2 if repeat is None or repeat > 1 else 1
    run = best = 0
    for t in range(times * period):
        run = run + 1 if t % period in steps else 0
        best = max(best, run)
    return best


def _units(
    path: str, key: str, r: RawSchedule, followers: tuple[int, ...], edges: set
) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...]]:
    """(agents, links) of one table, by its scope."""
    if r.scope == "receiver":
        if r.links is not None:
            raise ScenarioError(f'{path}: {key}.links: needs scope = "link"')
        if r.agents is None:
            raise ScenarioError(f"{path}: {key}.agents: the receivers it attacks are missing")
        for a in r.agents:
            if a not in followers:
                raise ScenarioError(
                    f"{path}: {key}.agents: {a} is not a follower id "
                    f"(receivers are 1..{len(followers)})"
                )
        return tuple(sorted(set(r.agents))), ()
    if r.agents is not None:
        raise ScenarioError(f'{path}: {key}.agents: scope "link" takes links, not agents')
    if r.links is None:
        raise ScenarioError(f'{path}: {key}.links: scope "link" needs links = [[s, r], ...]')
    for pair in r.links:
        if len(pair) != 2 or tuple(pair) not in edges:
            raise ScenarioError(f"{path}: {key}.links: {pair} is not an edge of topology.edges")
    return (), tuple(sorted({(p[0], p[1]) for p in r.links}))


def build_schedules(
    path: str,
    raw: tuple[RawSchedule, ...],
    followers: tuple[int, ...],
    max_burst: int,
    edges: set[tuple[int, int]] | None = None,
) -> tuple[Schedule, ...]:
    """The validated [[attack.schedule]] tables; ScenarioError names the file and the key. A
    burst longer than max_burst is refused unless the table says ignore_bound = true.

    Args:
        path: the file, for the messages.
        raw: the tables as read.
        followers: the follower ids.
        max_burst: the scenario's d.
        edges: the topology's (sender, receiver) pairs, for scope "link".
    """
    out = []
    for i, r in enumerate(raw):
        key = f"attack.schedule[{i}]"
        agents, links = _units(path, key, r, followers, edges or set())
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
        out.append(Schedule(agents, r.period, steps, r.start, r.repeat, r.ignore_bound,
                            r.scope, links))  # fmt: skip
    return tuple(out)
