"""The timing analysis as it was before the fates were columns, kept as the reference that the
columnar code must equal bit for bit (tests/test_fate_table.py).

It takes a record's fates and agent steps as one Python object per message (PacketFate,
AgentStep, as tests/legacy_reader.py reads them) and loops over them: the replay
(RecordedTiming), the record check (fate_problems), the `timing` object's per-link fates and
latencies, per-agent counts and hops, as testudo.agents.timing and testudo.analysis.timing /
hops computed them then.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from testudo.agents.delivery import Delivery
from testudo.agents.timing import DROPPED, HELD, LATE, ON_TIME, StepTiming, Timing, judge
from testudo.analysis.hops import HOPS, packet_hops
from testudo.analysis.timing import (
    _link_rows,
    _partitions,
    _receiver_rows,
    per_host,
    timing_sentences,
)
from testudo.model.errors import RunFileError
from testudo.model.messages import AgentStep, AttackerSight, PacketFate
from testudo.model.scenario import Scenario


def _ms(values: list, q: float, scale: float = 1.0) -> float | None:
    return float(np.percentile(values, q)) / scale if values else None


def legacy_hops_report(fates: list[PacketFate], steps: list[AgentStep],
                       processes: list[list[int]] | None) -> dict:  # fmt: skip
    """hops_report over objects."""
    begin = {(a.agent, a.step): a.begin_ns for a in steps if a.begin_ns is not None}
    hops = [h for h in (packet_hops(f, begin) for f in fates) if h is not None]
    per_hop = []
    for name in HOPS:
        got = [v for v in (getattr(h, name) for h in hops) if v is not None]
        per_hop.append({"hop": name, "ms_p50": _ms(got, 50, 1e6), "ms_p99": _ms(got, 99, 1e6),
                        "ms_max": max(got) / 1e6 if got else None})  # fmt: skip
    testbed = [h.testbed for h in hops]
    cpu = None
    if any(a.cpu_ns is not None for a in steps):
        cpu = []
        for group in processes or sorted({(a.agent,) for a in steps}):
            got = [a.cpu_ns for a in steps if a.agent == min(group) and a.cpu_ns is not None]
            cpu.append({"agents": list(group), "ms_p50": _ms(got, 50, 1e6),
                        "ms_mean": float(np.mean(got)) / 1e6 if got else None,
                        "ms_max": max(got) / 1e6 if got else None})  # fmt: skip
    return {"per_hop": per_hop, "testbed_latency_ms_p50": _ms(testbed, 50, 1e6),
            "testbed_latency_ms_p99": _ms(testbed, 99, 1e6), "cpu_ms_per_step": cpu}  # fmt: skip


def legacy_timing_report(run, fates: list[PacketFate], steps: list[AgentStep]) -> dict:
    """A real-time record's `timing` object, over objects (the loop of timing_report)."""
    sc, T = run.scenario, run.steps
    E = len(sc.edges)
    edge = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    fate = np.full((T, E), "", dtype=object)
    latency: list[list[float]] = [[] for _ in range(E)]
    A = len(sc.agents)
    overruns, missed, recorded = (np.zeros(A, dtype=int) for _ in range(3))
    for f in fates:
        if f.step < T:
            j = edge[(f.sender, f.receiver)]
            fate[f.step, j] = f.fate
            if f.arrival_ns is not None:
                latency[j].append((f.arrival_ns - f.sent_ns) / 1e6)
    for a in steps:
        if a.step < T:
            recorded[a.agent] += 1
            overruns[a.agent] += a.overrun
            missed[a.agent] += a.missed
    info = run.run_info["timing"]
    problems = legacy_fate_problems(sc, fates, steps, T, period_ns=info.get("period_ns"))
    processes = run.run_info.get("processes")
    per_link = _link_rows(sc, fate, latency)
    passed_all = sum(p["packets"] - p["dropped"] for p in per_link)
    out = {
        "mode": "realtime", "period_ms": info["period_ms"], "deadline": info["deadline"],
        "late": info["late"], "clock": info.get("clock"), "record_problems": len(problems),
        "record_problem_examples": problems[:5],
        "late_rate": sum(p["late"] for p in per_link) / passed_all if passed_all else 0.0,
        "per_link": per_link,
        "per_receiver": _receiver_rows(sc, fate != ON_TIME, per_link),
        "per_agent": [{"agent": a.id, "overruns": int(overruns[a.id]),
                       "missed_steps": int(missed[a.id]), "steps_recorded": int(recorded[a.id])}
                      for a in sc.agents],
        **legacy_hops_report(fates, steps, processes if isinstance(processes, list) else None),
    }  # fmt: skip
    if sc.hosts:
        out["per_host"] = per_host(sc, fate, latency, _partitions(run))
    out["sentences"] = timing_sentences(out)
    return out


class LegacyRecordedTiming:
    """The fates of a record, replayed: who missed which step, and which packets each
    receiver's inbox held at each step (PacketFate.used). What was recorded, nothing drawn."""

    def __init__(
        self,
        fates: Iterable[PacketFate],
        agent_steps: Iterable[AgentStep],
        steps: int,
        *,
        sights: Iterable[AttackerSight] = (),
    ) -> None:
        self.sights = tuple(sights)  # what the plug-in attackers saw (agents/plugin_sight.py)
        self._missed: dict[int, set[int]] = {}
        self._agents: dict[int, list[AgentStep]] = {}
        for a in agent_steps:
            self._agents.setdefault(a.step, []).append(a)
            if a.missed:
                self._missed.setdefault(a.step, set()).add(a.agent)
        self._use: dict[int, dict[int, list[tuple[int, int]]]] = {}
        self._fates: dict[int, list[PacketFate]] = {}
        self._left: list[PacketFate] = []
        for f in fates:
            if f.used is not None:
                if f.used < f.step:
                    raise RunFileError(
                        f"fates: the packet of step {f.step} from {f.sender} to {f.receiver} "
                        f"is used at the earlier step {f.used}"
                    )
                by = self._use.setdefault(f.used, {}).setdefault(f.receiver, [])
                by.append((f.sender, f.step))
            at = f.used if f.used is not None else f.step
            (self._fates.setdefault(at, []) if at < steps else self._left).append(f)
        self.steps = steps

    def missed(self, k: int) -> frozenset[int]:
        """The agents that missed step k, as the record says.

        Args:
            k: the step.
        """
        return frozenset(self._missed.get(k, ()))

    def step(self, k: int, offered: Mapping[int, Delivery], tau: np.ndarray | None) -> StepTiming:
        """Step k's timing as the record has it: what each receiver used, the
        packets' fates and the agents' steps.

        Args:
            k: the step.
            offered: {receiver: its delivery of step k} (only the receivers are read).
            tau: ignored: the record holds the outcome.
        """
        del tau  # the record holds the outcome
        use = {i: tuple(sorted(self._use.get(k, {}).get(i, ()))) for i in offered}
        agents = tuple(sorted(self._agents.get(k, ()), key=lambda a: a.agent))
        return StepTiming(k, use, tuple(self._fates.get(k, ())), agents)

    def finish(self) -> tuple[PacketFate, ...]:
        """The fates recorded after the last step (packets still in flight)."""
        return tuple(self._left)


def legacy_fate_problems(
    scenario: Scenario,
    fates: Iterable[PacketFate],
    agent_steps: Iterable[AgentStep],
    steps: int,
    *,
    period_ns: int | None = None,
) -> list[str]:
    """What is wrong with a fates record of `steps` steps (empty: nothing), whatever made it:
    the conformance check every driver's record must pass (tests/test_realtime.py).

    Every agent has one AgentStep per step, a missed one without a computation; every edge
    has one PacketFate per step its sender ran, none when it missed; a fate agrees with its
    times (on_time: arrival <= deadline, late: after, dropped and held: no arrival); the
    deadline is the receiver's tick plus the deadline share of the period; a packet is used at
    its own step or (late = "use") later, at a step its receiver ran, and not before it came.
    `period_ns`: the run's period when it is not the file's dt (`run --speed`).
    """
    timing = Timing.of(scenario) if period_ns is None else Timing.with_period(scenario, period_ns)
    out: list[str] = []
    at: dict[tuple[int, int], AgentStep] = {}
    for a in agent_steps:
        if a.step >= steps:
            continue
        if (a.step, a.agent) in at:
            out.append(f"agent {a.agent}, step {a.step}: two AgentStep records")
        at[(a.step, a.agent)] = a
        if a.missed and (a.begin_ns is not None or not a.overrun):
            out.append(f"agent {a.agent}, step {a.step}: missed, yet computed or no overrun")
        if not a.missed and (a.begin_ns is None or a.end_ns is None or a.begin_ns > a.end_ns
                             or a.begin_ns < a.tick_ns):  # fmt: skip
            out.append(f"agent {a.agent}, step {a.step}: its computation is not within its step")
    for k in range(steps):
        for i in scenario.agent_ids:
            if (k, i) not in at:
                out.append(f"agent {i}, step {k}: no AgentStep record")
    seen: set[tuple[int, int, int]] = set()
    for f in fates:
        if f.step >= steps:
            continue
        where = f"packet of step {f.step}, {f.sender} -> {f.receiver}"
        key = (f.step, f.sender, f.receiver)
        if key in seen:
            out.append(f"{where}: two fates")
        seen.add(key)
        sender, receiver = at.get((f.step, f.sender)), at.get((f.step, f.receiver))
        if sender is not None and sender.missed:
            out.append(f"{where}: its sender missed that step")
        if receiver is not None and f.deadline_ns != receiver.tick_ns + timing.deadline_ns:
            out.append(f"{where}: deadline {f.deadline_ns} is not the receiver's tick + "
                       f"{timing.deadline_ns} ns")  # fmt: skip
        arrived = f.arrival_ns is not None
        if f.fate in (DROPPED, HELD) and (arrived or f.used is not None):
            out.append(f"{where}: {f.fate}, yet it arrived or was used")
        if f.fate in (ON_TIME, LATE) and (
            not arrived or judge(f.arrival_ns, f.deadline_ns) != f.fate
        ):
            out.append(f"{where}: {f.fate} does not match its arrival and deadline")
        if f.used is not None:
            user = at.get((f.used, f.receiver))
            if f.used != f.step and (timing.late != "use" or f.used < f.step):
                out.append(f"{where}: used at step {f.used} under late = {timing.late!r}")
            elif user is None or user.missed:
                out.append(f"{where}: used at step {f.used}, when its receiver did not run")
            elif arrived and user.begin_ns is not None and f.arrival_ns > user.begin_ns:
                out.append(f"{where}: used at step {f.used} before it arrived")
        elif f.fate == ON_TIME and receiver is not None and not receiver.missed:
            out.append(f"{where}: on time to a running receiver, yet not used")
    for e in scenario.edges:
        for k in range(steps):
            sender = at.get((k, e.sender))
            if sender is not None and not sender.missed and (k, e.sender, e.receiver) not in seen:
                out.append(f"packet of step {k}, {e.sender} -> {e.receiver}: no fate")
    return out
