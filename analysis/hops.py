"""Where a real-time packet's time went: the hops of `analyze --json`'s `timing`.

A process run's fates carry each packet's stamps (testudo.model.messages.PacketFate), all in
ns since tick 0, so that its trip arrival - sent splits into

- sender_to_proxy: proxy_in - sent, the sender's put to the proxy's receipt;
- proxy: proxy_out - proxy_in - hold, the proxy's own share (the attack's hold left out);
- the hold: how long the attack held it (a latency draw, an [[attack.delay]]'s periods);
- proxy_to_receiver: arrival - proxy_out, the proxy's put to the receiver's receipt;

and then receiver_wait: from its receipt to the start of the computation that used it (the
receiver's AgentStep.begin_ns of the step `used`). The testbed's own latency is the trip less
the hold. On one host every process reads one CLOCK_MONOTONIC and every hop is meaningful;
across hosts only the per-process intervals are (the proxy's share, the hold, the receiver's
wait, the CPU time): the cross-process hops then also hold the clocks' offset.

cpu_ms_per_step is the CPU time each agent process used per step (AgentStep.cpu_ns, every
thread of the process). Older records, virtual ones and lockstep runs have no stamps: their
figures are None. :func:`hops_report` works on the record's columns
(testudo.agents.fate_table), every hop of every packet at once; :func:`packet_hops` gives one
packet's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from testudo.agents.fate_table import NONE, FateTable, PairIndex, StepTable
from testudo.model.messages import PacketFate

HOPS = ("sender_to_proxy", "proxy", "proxy_to_receiver", "receiver_wait")


@dataclasses.dataclass(frozen=True)
class PacketHops:
    """One arrived packet's hops in ns (receiver_wait None: it was never used)."""

    sender_to_proxy: int
    proxy: int
    hold: int
    proxy_to_receiver: int
    receiver_wait: int | None

    @property
    def trip(self) -> int:
        """arrival - sent: the sum of the hops up to the receipt, the hold included."""
        return self.sender_to_proxy + self.proxy + self.hold + self.proxy_to_receiver

    @property
    def testbed(self) -> int:
        """The trip less the attack's hold: the testbed's own latency."""
        return self.trip - self.hold


def packet_hops(f: PacketFate, begin_ns: dict[tuple[int, int], int]) -> PacketHops | None:
    """The hops of fate `f` (None: it did not arrive, or its record has no stamps);
    `begin_ns`: (agent, step) -> when that step's computation began."""
    stamps = (f.arrival_ns, f.proxy_in_ns, f.proxy_out_ns, f.hold_ns)
    if any(s is None for s in stamps):
        return None
    arrival, pin, pout, hold = stamps
    begin = None if f.used is None else begin_ns.get((f.receiver, f.used))
    return PacketHops(
        sender_to_proxy=pin - f.sent_ns,
        proxy=pout - pin - hold,
        hold=hold,
        proxy_to_receiver=arrival - pout,
        receiver_wait=None if begin is None else begin - arrival,
    )


def _ms(values_ns: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values_ns, q)) / 1e6 if len(values_ns) else None


def hops_report(fates: FateTable, steps: StepTable, processes: list[list[int]] | None) -> dict:
    """The `timing` keys per_hop, testbed_latency_ms_p50 / _p99 and cpu_ms_per_step.

    Args:
        fates: the record's packet fates (columns; a list of PacketFate is taken too).
        steps: the record's agent steps (columns, or a list of AgentStep).
        processes: the agents of each agent process (the record's run metadata; None: one
            process per agent).
    """
    fates, steps = FateTable.of(fates), StepTable.of(steps)
    hops = _hops(fates, steps)
    per_hop = []
    for name in HOPS:
        got = hops[name]
        per_hop.append({"hop": name, "ms_p50": _ms(got, 50), "ms_p99": _ms(got, 99),
                        "ms_max": int(got.max()) / 1e6 if len(got) else None})  # fmt: skip
    testbed = hops["testbed"]
    return {
        "per_hop": per_hop,
        "testbed_latency_ms_p50": _ms(testbed, 50),
        "testbed_latency_ms_p99": _ms(testbed, 99),
        "cpu_ms_per_step": _cpu(steps, processes),
    }


def _hops(f: FateTable, steps: StepTable) -> dict[str, np.ndarray]:
    """Every stamped packet's hops in ns, in record order (as packet_hops each), and its
    testbed latency; receiver_wait over those used at a step whose begin is recorded."""
    stamped = (
        (f.arrival_ns != NONE)
        & (f.proxy_in_ns != NONE)
        & (f.proxy_out_ns != NONE)
        & (f.hold_ns != NONE)
    )
    arrival, pin, pout = f.arrival_ns[stamped], f.proxy_in_ns[stamped], f.proxy_out_ns[stamped]
    hold, sent = f.hold_ns[stamped], f.sent_ns[stamped]
    began = steps.begin_ns != NONE  # the last begin of each (step, agent)
    index = PairIndex(steps.step[began], steps.agent[began], np.flatnonzero(began))
    row = index.find(f.used[stamped], f.receiver[stamped])
    waited = row >= 0
    return {
        "sender_to_proxy": pin - sent,
        "proxy": pout - pin - hold,
        "proxy_to_receiver": arrival - pout,
        "receiver_wait": steps.begin_ns[row[waited]] - arrival[waited],
        "testbed": arrival - sent - hold,
    }


def _cpu(steps: StepTable, processes: list[list[int]] | None) -> list[dict] | None:
    """Per agent process: its CPU time per step (ms), p50, mean and max over its steps."""
    measured = steps.cpu_ns != NONE
    if not measured.any():
        return None
    groups = processes or [(a,) for a in sorted(set(steps.agent.tolist()))]
    out = []
    for group in groups:
        first = min(group)  # every agent of a process has the process's figure: take one
        got = steps.cpu_ns[measured & (steps.agent == first)]
        out.append({"agents": list(group), "ms_p50": _ms(got, 50),
                    "ms_mean": float(np.mean(got)) / 1e6 if len(got) else None,
                    "ms_max": int(got.max()) / 1e6 if len(got) else None})  # fmt: skip
    return out
