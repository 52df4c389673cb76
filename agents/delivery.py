"""Which receiver gets which packet: the one transport-free delivery rule of testudo.

The simulator (testudo.agents.simulate), the batched engine (testudo.agents.batched) and the
attack proxy (testudo.network.proxy) all decide delivery here. At step k the packet on the
directed edge j -> i has one fate:

- DELIVERED: j's packet of step k came and the attack spared the edge;
- DROPPED:   it came and the attack (testudo.agents.dos) dropped it;
- MISSING:   no packet of j came (a dead or frozen sender; only the proxy sees this).

Counts follow: sent = dropped + delivered over the packets that came. Edges are kept in one
order everywhere (:class:`Links`): by receiver, then by sender, the order of the attack chains.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Generic, TypeVar

import numpy as np

from testudo.scenario import Scenario

DELIVERED, DROPPED, MISSING = 1, 0, -1
P = TypeVar("P")


@dataclasses.dataclass(frozen=True, eq=False)
class Links:
    """The directed edges of a scenario, sorted by receiver, then sender.

    Attributes:
        sender, receiver, weight: [edge] arrays.
        pairs: (sender, receiver) per edge.
        agents: how many agents (leader included).
    """

    sender: np.ndarray
    receiver: np.ndarray
    weight: np.ndarray
    pairs: tuple[tuple[int, int], ...]
    agents: int

    @classmethod
    def of(cls, scenario: Scenario) -> Links:
        edges = [(s, a.id, w) for a in scenario.agents[1:] for s, w in scenario.in_neighbours(a.id)]
        return cls(
            sender=np.array([e[0] for e in edges], dtype=np.int64),
            receiver=np.array([e[1] for e in edges], dtype=np.int64),
            weight=np.array([e[2] for e in edges], dtype=float),
            pairs=tuple((s, r) for s, r, _ in edges),
            agents=len(scenario.agents),
        )

    def __len__(self) -> int:
        return len(self.pairs)

    def into(self, receiver: int) -> slice:
        """The edges into `receiver` (contiguous in this order)."""
        return self._into[receiver][0]

    @functools.cached_property
    def _into(self) -> dict[int, tuple[slice, list[int], Links]]:
        """receiver -> (its edges, their senders, the Links of just those edges)."""
        out = {}
        for r in range(1, self.agents):
            lo = int(np.searchsorted(self.receiver, r, side="left"))
            hi = int(np.searchsorted(self.receiver, r, side="right"))
            sl = slice(lo, hi)
            sub = Links(self.sender[sl], self.receiver[sl], self.weight[sl], self.pairs[sl],
                        self.agents)  # fmt: skip
            out[r] = (sl, self.sender[sl].tolist(), sub)
        return out


def fates(links: Links, present: np.ndarray | None, drop: np.ndarray) -> np.ndarray:
    """The fate of every edge's packet at one step, [..., edge] int8.

    Args:
        links: the edges.
        present: [..., agent] bool, the sender's packet of the step came; None: every packet
            came (an in-process driver).
        drop: [..., edge] bool, the attack drops the edge at the step.
    """
    fate = np.where(drop, np.int8(DROPPED), np.int8(DELIVERED))
    if present is not None:
        fate[~np.take(present, links.sender, axis=-1)] = MISSING
    return fate


@dataclasses.dataclass(frozen=True)
class Delivery(Generic[P]):
    """One receiver's share of a step: the delivered packets and the senders of the others."""

    receiver: int
    delivered: tuple[P, ...]
    dropped: tuple[int, ...]
    missing: tuple[int, ...]

    @property
    def sent(self) -> int:
        """Packets that came for this receiver (dropped or delivered)."""
        return len(self.delivered) + len(self.dropped)


def inbox(links: Links, receiver: int, packets: Mapping[int, P], drop: np.ndarray) -> Delivery[P]:
    """What `receiver` gets at one step, by :func:`fates`.

    Args:
        links: the edges.
        receiver: the receiving agent.
        packets: sender -> its packet of the step, for the senders whose packet came.
        drop: [edge] bool, the attack's decision for the step.
    """
    sl, senders, sub = links._into[receiver]
    present = np.zeros(links.agents, dtype=bool)
    present[[s for s in senders if s in packets]] = True
    fate = fates(sub, present, drop[sl]).tolist()
    return Delivery(
        receiver,
        tuple(packets[s] for s, f in zip(senders, fate, strict=True) if f == DELIVERED),
        tuple(s for s, f in zip(senders, fate, strict=True) if f == DROPPED),
        tuple(s for s, f in zip(senders, fate, strict=True) if f == MISSING),
    )
