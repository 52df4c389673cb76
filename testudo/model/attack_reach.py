"""Who and when an attack reaches, shared by every kind of attack table: receivers
(`targets`) or directed `links`, within the steps [start, stop), and the number types of
the attack keys (testudo.model.attack_config re-exports them)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

from msgspec import Meta

from testudo.model.errors import ScenarioError
from testudo.model.schema import Table

Scope = Literal["receiver", "link"]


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
        """Whether the model attacks at `step` (in [start, stop))."""
        return self.start <= step and (self.stop is None or step < self.stop)

    @property
    def units(self) -> tuple:
        """The model's chains: receiver ids, or (sender, receiver) pairs."""
        return self.targets if self.scope == "receiver" else self.links


# what the record calls a drop that no model made (messages.PacketFate): never a model's name
NOT_MODEL_NAMES = frozenset({"bernoulli", "schedule", "forced"})


def claim_name(path: str, key: str, name: str, seen: set[str]) -> str:
    """`name` for the model at `key`, added to `seen`: a name is one model's, whatever its
    kind; ScenarioError names the file and the key when another model or the record has it."""
    if name in seen or name in NOT_MODEL_NAMES:
        raise ScenarioError(f"{path}: {key}.name: {name!r} is taken by another model")
    seen.add(name)
    return name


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
