"""The proxy's records, transport-free: a step's proxy/step record and a receiver's inbox from
the deliveries of agents/delivery.py, and the attack's tallies for the run's summary. The
proxies (network/proxy.py, network/proxy_realtime.py) and the in-process recorder
(network/simulated.py) write them alike."""

from __future__ import annotations

from collections.abc import Iterable

from testudo.agents.delivery import Delivery
from testudo.agents.dos import AttackDecision, effective_attack_rate
from testudo.model.messages import Delay, Drop, Inbox, Packet, ProxyStep, ReceiverAttack
from testudo.model.scenario import Scenario


def step_record(
    decision: AttackDecision,
    boxes: Iterable[Delivery],
    *,
    link: bool,
    missing: list[int],
    in_flight: int = 0,
) -> ProxyStep:
    """The proxy/step record of one step from its inboxes (the simulator's recorder too)."""
    boxes = list(boxes)
    by: dict[str, int] = {}
    for b in boxes:
        for _, _, sources in b.drops:
            for name in sources:
                by[name] = by.get(name, 0) + 1
    return ProxyStep(
        step=decision.step,
        attacked=list(decision.attacked),
        sent=sum(b.sent for b in boxes),
        dropped=sum(len(b.dropped) for b in boxes),
        delivered=sum(len(b.delivered) for b in boxes),
        dropped_edges=list(decision.dropped_edges) if link else None,
        missing=missing,
        delayed=sum(len(b.delayed) for b in boxes),
        in_flight=in_flight,
        dropped_by=dict(sorted(by.items())),
        hits={name: units for name, units in decision.hits.items() if units},
        clipped={name: units for name, units in decision.clipped.items() if units},
    )


def inbox_record(step: int, d: Delivery[Packet], missing: list[int], lost: list[int]) -> Inbox:
    """The inbox message of one receiver's delivery (the simulator's recorder too)."""
    return Inbox(
        step,
        d.receiver,
        list(d.delivered),
        list(d.dropped),
        missing,
        lost,
        [Drop(s, k, list(by)) for s, k, by in d.drops],
        [Delay(s, t) for s, t in d.delayed],
        list(d.deceived),
    )


def step_of(p: Packet) -> int:
    """A packet's step (the key Transit orders packets by)."""
    return p.step


class AttackStats:
    """Per receiver: attacked steps and the longest run of consecutive attacked steps."""

    def __init__(self, receivers: tuple[int, ...]) -> None:
        self.steps = 0
        self.attacked = dict.fromkeys(receivers, 0)
        self.longest = dict.fromkeys(receivers, 0)
        self._run = dict.fromkeys(receivers, 0)

    def add(self, attacked: tuple[int, ...]) -> None:
        """Count one step whose attacked receivers are `attacked`."""
        self.steps += 1
        hit = set(attacked)
        for r in self.attacked:
            self._run[r] = self._run[r] + 1 if r in hit else 0
            self.attacked[r] += r in hit
            self.longest[r] = max(self.longest[r], self._run[r])

    def receivers(self, sc: Scenario) -> dict[str, ReceiverAttack]:
        """Per receiver (its id as a string): the nominal, effective and measured attack rates
        and the longest burst, for the run's summary."""
        cfg = sc.attack
        alpha, d = cfg.probability, cfg.max_burst
        out = {}
        for r in self.attacked:
            targeted = r in cfg.targets
            out[str(r)] = ReceiverAttack(
                nominal=alpha if targeted else 0.0,
                effective=effective_attack_rate(alpha, d) if targeted else 0.0,
                measured=self.attacked[r] / self.steps if self.steps else 0.0,
                longest_burst=self.longest[r],
            )
        return out
