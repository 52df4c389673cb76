"""Deception attacks: packets changed or replayed in flight, their scenario keys
([[attack.inject]], [[attack.replay]]), frozen configs, build and live retune
(docs/attacks.md, "Deception"; testudo.model.attack_config re-exports them)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.attack_reach import NonNegInt, Reach, StopStep, Unit, _Reach, _reach, claim_name
from testudo.model.errors import ScenarioError
from testudo.model.schema import Table

# ---------------------------------------------------------------------------------------------
# Deception: packets changed or replayed in flight (docs/attacks.md, "Deception").

DECEPTION_KINDS = ("inject", "replay")
InjectMode = Literal["offset", "ramp", "scale", "noise"]


class RawInject(_Reach, kw_only=True):
    """The raw [[attack.inject]] table: false data added to x^ of the packets of its
    targets, links or senders, per packet with `probability`, by `mode` with `value`."""

    senders: list[int] | None = None
    probability: Unit = 1.0
    mode: InjectMode = "offset"
    value: list[float]


class RawReplay(Table, kw_only=True):
    """The raw [[attack.replay]] table: the packets `senders` sent in the steps
    [capture[0], capture[1]) delivered to `targets` (default: every out-neighbour of the
    senders) instead of the live ones, from `start` to `stop`."""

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
        """Whether the injection acts on the packets of `step` (in [start, stop))."""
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
        """Whether the replay replaces the packets of `step` (in [start, stop))."""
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
    seen = set(taken)
    agents = (0, *followers)

    def name_of(kind: str, i: int, name: str | None) -> tuple[str, str]:
        key = f"attack.{kind}[{i}]"
        return key, claim_name(path, key, name or f"{kind}[{i}]", seen)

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


def _reached_edges(
    path: str,
    key: str,
    raw: _Reach,
    reach: Reach,
    followers: tuple[int, ...],
    edges: set,
) -> tuple[tuple[int, int], ...]:
    """The edges a per-packet model (inject, latency) acts on: its links, or the in-edges of
    its targets, narrowed to its senders; by receiver, then sender.

    `raw` is a RawInject or a testudo.model.attack_timing.RawLatency: a reach with `senders`.
    """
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
