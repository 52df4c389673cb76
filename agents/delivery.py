"""Which receiver gets which packet: the one transport-free delivery rule of testudo.

The simulator (testudo.agents.simulate), the batched engine (testudo.agents.batched) and the
attack proxy (testudo.network.proxy) all decide delivery here. At step k the packet on the
directed edge j -> i has one fate:

- DELIVERED: j's packet of step k came and the attack spared the edge;
- DROPPED:   it came and the attack (testudo.agents.dos) dropped it;
- MISSING:   no packet of j came (a dead or frozen sender; only the proxy sees this).

With delay models (:class:`Transit`) a packet of step k joins the inbox of step k + tau and
meets the attack of that step there; over steps 0..k, sent = dropped + delivered + in flight.
Without them, sent = dropped + delivered at every step. Edges are kept in one
order everywhere (:class:`Links`): by receiver, then by sender, the order of the attack chains.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from testudo.model.scenario import Scenario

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
        """The edges of `scenario`'s graph into every follower, in this order."""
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
    """One receiver's share of a step.

    Attributes:
        delivered: the packets it gets (with delay models, some of earlier steps).
        dropped: the senders of the packets the attack dropped (one per packet).
        missing: senders whose packet of the step never came.
        drops: (sender, packet step, attacking sources) per dropped packet.
        delayed: (sender, tau) per packet of this step still in flight.
        sent: the packets of this step that came for this receiver.
        deceived: the ground truth of this step's packets a deception attack changed
            (testudo.model.messages.Deceived), whatever their fate.
    """

    receiver: int
    delivered: tuple[P, ...]
    dropped: tuple[int, ...]
    missing: tuple[int, ...]
    drops: tuple[tuple[int, int, tuple[str, ...]], ...] = ()
    delayed: tuple[tuple[int, int], ...] = ()
    sent: int = 0
    deceived: tuple = ()


class Decision(Protocol):
    """What delivery needs of an attack decision (testudo.agents.dos.AttackDecision)."""

    step: int
    drop: np.ndarray
    tau: np.ndarray | None
    deception: Any  # testudo.agents.deception.DeceptionStep | None

    def droppers(self, edge: int) -> list[str]:
        """The sources (attack models) that attack `edge` at this step."""


def inbox(links: Links, receiver: int, packets: Mapping[int, P], decision: Decision) -> Delivery[P]:
    """What `receiver` gets at one step without delays: :func:`fates` per edge, edge by edge
    in plain Python (a receiver has a few edges; numpy's per-call cost was most of an
    inbox's time under cProfile).

    Args:
        links: the edges.
        receiver: the receiving agent.
        packets: sender -> its packet of the step, for the senders whose packet came.
        decision: the attack's decision for the step.
    """
    packets, deceived = _deceive(receiver, packets, decision)
    sl, senders, _ = links._into[receiver]
    k, lo = decision.step, sl.start
    delivered, dropped, missing, drops = [], [], [], []
    for e, (s, drop) in enumerate(zip(senders, decision.drop[sl].tolist(), strict=True)):
        if s not in packets:  # MISSING whatever the attack
            missing.append(s)
        elif drop:
            dropped.append(s)
            drops.append((s, k, tuple(decision.droppers(lo + e))))
        else:
            delivered.append(packets[s])
    return Delivery(
        receiver,
        tuple(delivered),
        tuple(dropped),
        tuple(missing),
        tuple(drops),
        (),
        len(senders) - len(missing),
        deceived,
    )


def _deceive(receiver: int, packets: Mapping, decision: Decision) -> tuple[Mapping, tuple]:
    """The step's packets as the deception attacks change them for `receiver`, before the DoS
    and the delays decide their fate (testudo.agents.deception)."""
    if decision.deception is None:
        return packets, ()
    return decision.deception.apply(receiver, packets)


class Transit(Generic[P]):
    """Delivery with delay models: packets in flight, per receiver and arrival step.

    The packet that j sends at step k to i with delay tau joins i's inbox of step k + tau,
    where the attack of that step may still drop it. Call :meth:`inbox` once per receiver
    and step, in step order.
    """

    def __init__(self, links: Links) -> None:
        self.links = links
        self._flight: dict[tuple[int, int], list[tuple[int, int, P]]] = {}  # (step, rcv) ->
        self.in_flight = 0

    def inbox(
        self, receiver: int, packets: Mapping[int, P], decision: Decision, step_of
    ) -> Delivery[P]:
        """What `receiver` gets at `decision.step`: earlier packets arriving now and this
        step's packets with tau 0, less what the step's attack drops. `step_of(packet)` gives
        a packet's step."""
        if decision.tau is None:
            return inbox(self.links, receiver, packets, decision)
        packets, deceived = _deceive(receiver, packets, decision)
        sl, senders, _ = self.links._into[receiver]
        k = decision.step
        arriving = self._flight.pop((k, receiver), [])
        self.in_flight -= len(arriving)
        missing, delayed, sent = [], [], 0
        for e, s in enumerate(senders, start=sl.start):
            if s not in packets:
                missing.append(s)
                continue
            sent += 1
            tau = int(decision.tau[e])
            if tau == 0:
                arriving.append((e, s, packets[s]))
            else:
                self._flight.setdefault((k + tau, receiver), []).append((e, s, packets[s]))
                self.in_flight += 1
                delayed.append((s, tau))
        arriving.sort(key=lambda t: (t[0], step_of(t[2])))
        delivered = tuple(p for e, _, p in arriving if not decision.drop[e])
        lost = [(e, s, p) for e, s, p in arriving if decision.drop[e]]
        return Delivery(
            receiver,
            delivered,
            tuple(s for _, s, _ in lost),
            tuple(missing),
            tuple((s, step_of(p), tuple(decision.droppers(e))) for e, s, p in lost),
            tuple(delayed),
            sent,
            deceived,
        )


class DelayLine:
    """:class:`Transit` vectorised over R runs, for the batched engine and the growth Monte
    Carlo: per edge, slot (k + tau) mod (D + 1) holds the newest packet arriving at step
    k + tau (an older one there would be ignored anyway) and how many arrive then."""

    def __init__(self, depth: int, R: int, E: int, n: int, m: int) -> None:
        S = depth + 1
        self.S = S
        self.has = np.zeros((S, R, E), dtype=bool)
        self.count = np.zeros((S, R, E), dtype=np.int64)
        self.step = np.zeros((S, R, E), dtype=np.int64)
        self.x = np.zeros((S, R, E, n))
        self.u = np.zeros((S, R, E, m))
        self.used = np.full((R, E), -1, dtype=np.int64)  # step of the packet last used
        self._r, self._e = np.indices((R, E))

    def send(self, k: int, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> None:
        """Put step k's packets in flight, to arrive at step k + tau.

        Args:
            k: the sending step.
            tau: [R, E] int, each packet's delay (at most the depth D).
            x: [R, E, n], the sender's state estimate in each packet.
            u: [R, E, m], the sender's input in each packet.
        """
        slot = (k + tau) % self.S
        r, e = self._r, self._e
        self.has[slot, r, e] = True
        self.count[slot, r, e] += 1
        self.step[slot, r, e] = k
        self.x[slot, r, e] = x
        self.u[slot, r, e] = u

    def arrive(self, k, drop, A_T, Bb_T, drive_u0, mode, shift=None):
        """(used [R, E], x* at k, u of the packet, dropped packets [R]) for step k's arrivals.

        A delivered packet newer than the one last used is predicted forward by its age with
        (7), one step at a time as NeighbourPredictor does. `shift` [step, R, n] (the leader
        frame): what a copy loses when carried to each step (testudo.agents.frame)."""
        s = k % self.S
        newer = self.has[s] & ~drop & (self.step[s] > self.used)
        age = k - self.step[s]
        x, u = self.x[s].copy(), self.u[s].copy()
        if mode != "none" or shift is not None:
            drive = drive_u0 if mode == "predict" else _matmul(u, Bb_T)  # unused for "none"
            for a in range(int(age.max(initial=0))):
                nxt = x if mode == "none" else _matmul(x, A_T) + drive
                if shift is not None:  # the step a packet of step j is carried to: j + a + 1
                    nxt = nxt - shift[np.minimum(self.step[s] + a + 1, k), self._r]
                x = np.where((newer & (age > a))[..., None], nxt, x)
        self.used = np.where(newer, self.step[s], self.used)
        lost = (self.count[s] * drop).sum(axis=1)
        self.has[s] = False
        self.count[s] = 0
        return newer, x, u, lost


def _matmul(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X @ M over the last axis, as one 2-D product."""
    return (X.reshape(-1, X.shape[-1]) @ M).reshape(*X.shape[:-1], M.shape[-1])
