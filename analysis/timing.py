"""What the network's timing did to a run: the `timing` object of `analyze --json`.

A real-time record (docs/realtime.md) has every packet's fate (testudo.model.messages.PacketFate)
and every agent step's timing (AgentStep), which the reader keeps as columns
(testudo.agents.fate_table: RunData.fates, .agent_steps); everything here is computed from
the columns, with no object per message. Per directed link sender -> receiver:

- latency_ms_p50 / p99 / max: arrival - sent over the packets that arrived (the sender's and
  the receiver's clock are one clock on one host or in the virtual model);
- late_rate: the share of the link's packets that the attack did not drop and that came after
  the receiver's deadline (or never: held).

Per receiver, a packet of step k is *lost* at step k unless it was on time: dropped, late,
held, or never sent (a stalled sender). loss_rate is the lost share of its in-packets and
longest_burst the longest run of consecutive lost steps on one of its links: the age the
predictor (7) must bridge, which Theorem 1 assumes is at most d (attack.max_burst).
Per agent: the steps that overran and those missed (a frozen process). Per host (a scenario
with [[hosts]], docs/hosts.md), over the links that start or end on one of its agents:
late_rate, missing_rate (the share of those links' steps whose packet was not on time: a cut
or saturated link shows here), latency_ms_p99, and partitions (its link cuts on the record).
`record_problems` counts what in a real-time record breaks the timing model
(testudo.agents.timing_record.fate_problems).
A process run's stamps split each trip into hops (testudo.analysis.hops: per_hop, the testbed's
own latency, the CPU time per step of each agent process; None without stamps).

A lockstep run has no clock: timing is computed from its inbox records (mode "lockstep"), where
a packet is late only if a delay model delivered it at a later step, and nothing is missed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from testudo.agents.attack_theory import NetworkCheck, network_check
from testudo.agents.fate_table import FATES, NONE, FateTable, StepTable, edge_of, repeats
from testudo.agents.timing import DROPPED, HELD, LATE, ON_TIME
from testudo.agents.timing_record import RecordedTiming, fate_problems
from testudo.agents.trajectory import Trajectory
from testudo.analysis.hops import hops_report
from testudo.analysis.reader import RunData
from testudo.model.messages import Event
from testudo.model.scenario import Scenario


def fates_of(run: RunData) -> tuple[FateTable, StepTable]:
    """The run's fates and agent steps, as columns in record order (iterating a table gives
    its rows as PacketFate / AgentStep); empty tables for a lockstep record.

    Args:
        run: the run (testudo.analysis.reader.RunData).
    """
    return run.fates, run.agent_steps


def recorded_timing(run: RunData) -> RecordedTiming:
    """The record's fates as a timing source for the in-process loop (simulate --fates)."""
    fates, steps = fates_of(run)
    sights = [s for s in run.other.get("proxy/sight", []) if s.step < run.steps]
    return RecordedTiming(fates.take(fates.step < run.steps),
                          steps.take(steps.step < run.steps), run.steps,
                          sights=sights)  # fmt: skip


def first_difference(run: RunData, replayed: Trajectory) -> str | None:
    """None when `replayed` has the record's states bit for bit (x, z, x^, u), else where they
    first differ: the conformance check of a fates replay, shared by every driver's tests."""
    first = None
    for name in ("x", "z", "x_hat", "u"):
        got, want = getattr(replayed, name)[: run.steps], getattr(run, name)
        same = ((got == want) | (np.isnan(got) & np.isnan(want))).all(axis=-1)
        if not same.all():
            k, i = (int(v) for v in np.argwhere(~same)[0])
            if first is None or k < first[0]:
                first = (k, i, name)
    return (
        None if first is None else f"{first[2]} of agent {first[1]} differs from step {first[0]} on"
    )


def is_realtime(run: RunData) -> bool:
    """Whether the run was a real-time one (its "run" metadata says so).

    Args:
        run: the run (testudo.analysis.reader.RunData).
    """
    info = run.run_info.get("timing")
    return isinstance(info, dict) and info.get("mode") == "realtime"


def _longest(flags: np.ndarray) -> int:
    best = cur = 0
    for f in flags.tolist():
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def _ms(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def timing_report(run: RunData) -> dict:
    """The `timing` object: mode, period_ms, deadline, late, per_link, per_receiver, per_agent."""
    sc, T = run.scenario, run.steps
    E = len(sc.edges)
    edge = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    fate = np.full((T, E), "", dtype=object)  # "" no packet (a missed sender)
    latency: list[list[float]] = [[] for _ in range(E)]
    realtime = is_realtime(run)
    overruns = np.zeros(len(sc.agents), dtype=int)
    missed = np.zeros(len(sc.agents), dtype=int)
    recorded = np.zeros(len(sc.agents), dtype=int)
    if realtime:
        fates, steps = fates_of(run)
        _fill_fates(fates, edge, fate, latency)
        inside = steps.step < T
        agent = steps.agent[inside]
        np.add.at(recorded, agent, 1)
        np.add.at(overruns, agent, steps.overrun[inside])
        np.add.at(missed, agent, steps.missed[inside])
        info = run.run_info["timing"]
        period = info.get("period_ns")  # a process run's; else the file's dt
        problems = fate_problems(sc, fates, steps, T, period_ns=period)
        head = {"mode": "realtime", "period_ms": info["period_ms"], "deadline": info["deadline"],
                "late": info["late"], "clock": info.get("clock"), "record_problems": len(problems),
                "record_problem_examples": problems[:5]}  # fmt: skip
        processes = run.run_info.get("processes")
        hops = hops_report(fates, steps, processes if isinstance(processes, list) else None)
    else:
        f1 = run.fate
        fate[(f1 == 1) & (run.delay == 0)] = ON_TIME
        fate[((f1 == 1) & (run.delay > 0)) | (f1 == 2)] = LATE
        fate[f1 == 0] = DROPPED
        recorded[:] = T
        head = {"mode": "lockstep", "period_ms": sc.run.dt * 1e3, "deadline": None,
                "late": None, "clock": None, "record_problems": 0,
                "record_problem_examples": []}  # fmt: skip
        hops = {"per_hop": None, "testbed_latency_ms_p50": None, "testbed_latency_ms_p99": None,
                "cpu_ms_per_step": None}  # fmt: skip
    lost = fate != ON_TIME
    per_link = _link_rows(sc, fate, latency)
    per_receiver = _receiver_rows(sc, lost, per_link)
    per_agent = [{"agent": a.id, "overruns": int(overruns[a.id]),
                  "missed_steps": int(missed[a.id]), "steps_recorded": int(recorded[a.id])}
                 for a in sc.agents]  # fmt: skip
    passed_all = sum(p["packets"] - p["dropped"] for p in per_link)
    out = {
        **head,
        "late_rate": sum(p["late"] for p in per_link) / passed_all if passed_all else 0.0,
        "per_link": per_link,
        "per_receiver": per_receiver,
        "per_agent": per_agent,
        **hops,
    }
    if sc.hosts:
        out["per_host"] = per_host(sc, fate, latency, _partitions(run))
    out["sentences"] = timing_sentences(out)
    return out


def _fill_fates(fates: FateTable, edge: dict, fate: np.ndarray, latency: list[list[float]]) -> None:
    """fate[step, edge] the last fate of each packet of the run's steps (as strings), and
    latency[edge] the arrival - sent (ms) of its arrived packets, in record order."""
    inside = fates.step < fate.shape[0]
    k = fates.step[inside]
    j = edge_of(edge, fates.sender[inside], fates.receiver[inside])
    last = ~repeats(k[::-1], j[::-1])[::-1]  # a packet recorded twice: its last fate
    fate[k[last], j[last]] = fates.strings("fate")[inside][last]
    arrival = fates.arrival_ns[inside]
    came = arrival != NONE
    ms = (arrival[came] - fates.sent_ns[inside][came]) / 1e6
    for e, values in enumerate(latency):
        values.extend(ms[j[came] == e].tolist())


def _link_rows(sc: Scenario, fate: np.ndarray, latency: list[list[float]]) -> list[dict]:
    """timing's per_link: each edge's packets by fate (fate: [step, edge]) and latencies."""
    per_link = []
    for j, e in enumerate(sc.edges):
        col = fate[:, j]
        passed = int(np.sum((col != DROPPED) & (col != "")))
        late = int(np.sum((col == LATE) | (col == HELD)))
        lat = latency[j]
        per_link.append({
            "sender": e.sender, "receiver": e.receiver, "packets": int(np.sum(col != "")),
            "dropped": int(np.sum(col == DROPPED)), "late": late,
            "missing": int(np.sum(col == "")),
            "late_rate": late / passed if passed else 0.0,
            "latency_ms_p50": _ms(lat, 50), "latency_ms_p99": _ms(lat, 99),
            "latency_ms_max": max(lat) if lat else None,
        })  # fmt: skip
    return per_link


def _receiver_rows(sc: Scenario, lost: np.ndarray, per_link: list[dict]) -> list[dict]:
    """timing's per_receiver: each follower's loss (lost: [step, edge] not on time), late rate
    and longest burst against the scenario's bound d."""
    d = sc.attack.max_burst
    per_receiver = []
    for a in sc.agents[1:]:
        cols = [j for j, e in enumerate(sc.edges) if e.receiver == a.id]
        burst = max(_longest(lost[:, j]) for j in cols)
        per_receiver.append({
            "receiver": a.id, "loss_rate": float(lost[:, cols].mean()),
            "late_rate": float(np.mean([per_link[j]["late_rate"] for j in cols])),
            "longest_burst": burst, "burst_bound": d, "bound_exceeded": burst > d,
        })  # fmt: skip
    return per_receiver


def _partitions(run: RunData) -> dict[str, int]:
    cuts: dict[str, int] = {}
    for m in run.other.get("events", []):
        if isinstance(m, Event) and m.event == "partitioned":
            host = m.role.removeprefix("host/")
            cuts[host] = cuts.get(host, 0) + 1
    return cuts


def per_host(
    sc: Scenario, fate: np.ndarray, latency: list[list[float]], partitions: dict[str, int]
) -> list[dict]:
    """The timing of each host's links (those with an end on one of its agents).

    Args:
        sc: the scenario (its hosts and edges).
        fate: (steps, edges) fates, "" where no packet was sent.
        latency: per edge, the arrival - sent of its arrived packets (ms).
        partitions: host name -> its number of link cuts on the record.
    """
    out = []
    for h in sc.hosts:
        cols = [j for j, e in enumerate(sc.edges) if e.sender in h.agents or e.receiver in h.agents]
        sub = fate[:, cols]
        passed = int(np.sum((sub != DROPPED) & (sub != "")))
        late = int(np.sum((sub == LATE) | (sub == HELD)))
        lat = [v for j in cols for v in latency[j]]
        out.append({
            "host": h.name, "late_rate": late / passed if passed else 0.0,
            "missing_rate": float(np.mean(sub != ON_TIME)) if cols else 0.0,
            "latency_ms_p99": _ms(lat, 99), "partitions": partitions.get(h.name, 0),
        })  # fmt: skip
    return out


def timing_sentences(t: dict) -> list[str]:
    """The timing in words, for the report."""
    out = []
    if t["record_problems"]:
        out.append(f"the fates record breaks the timing model {t['record_problems']} times, "
                   f"first: {t['record_problem_examples'][0]}")  # fmt: skip
    over = [r for r in t["per_receiver"] if r["bound_exceeded"]]
    if over:
        d = over[0]["burst_bound"]
        saw = "; ".join(f"receiver {r['receiver']} saw {r['longest_burst']}" for r in over)
        out.append(f"Theorem 1 assumes bursts of at most d = {d}; {saw}")
    elif t["per_receiver"]:
        d = t["per_receiver"][0]["burst_bound"]
        worst = max(r["longest_burst"] for r in t["per_receiver"])
        out.append(f"every receiver's bursts stayed within d = {d} (longest {worst})")
    for p in t["per_link"]:
        if p["late_rate"] > 0.05:
            out.append(f"link {p['sender']} -> {p['receiver']}: {100 * p['late_rate']:.0f} % of "
                       f"its packets late (late = {t['late']!r})")  # fmt: skip
    for a in t["per_agent"]:
        if a["missed_steps"] or a["overruns"]:
            out.append(f"agent {a['agent']}: {a['missed_steps']} steps missed, "
                       f"{a['overruns']} overruns")  # fmt: skip
    return out


@dataclasses.dataclass(frozen=True)
class MeasuredNetwork(NetworkCheck):
    """`check --run`'s `network`: Theorem 1 and the attack figures with a recorded run's losses
    (the NetworkCheck fields, first), and where they were measured.

    Attributes:
        run: the record's files.
        mode: "lockstep" or "realtime", the record's timing.
        worst_receiver: the receiver whose loss rate (then longest burst) was the worst: its
            loss rate stands in for alpha; the longest burst is every receiver's longest.
        sentences: the record's timing in words (timing_sentences).
    """

    run: tuple[str, ...]
    mode: str
    worst_receiver: int
    sentences: tuple[str, ...]

    def to_json(self) -> dict[str, float | int | bool | str | list[str] | None]:
        """The figures as plain JSON values: the check's, then run, mode, worst_receiver and
        sentences."""
        return {
            **super().to_json(),
            "run": list(self.run),
            "mode": self.mode,
            "worst_receiver": self.worst_receiver,
            "sentences": list(self.sentences),
        }


def measured_network(run: RunData) -> MeasuredNetwork:
    """`check --run`: Theorem 1 and the attack rates with the network's measured loss rate and
    longest burst (the worst receiver's), testudo.agents.attack_theory.network_check.

    Args:
        run: a record of the scenario (its fates or inbox records).
    """
    t = timing_report(run)
    worst = max(t["per_receiver"], key=lambda r: (r["loss_rate"], r["longest_burst"]))
    check = network_check(run.scenario, worst["loss_rate"],
                          max(r["longest_burst"] for r in t["per_receiver"]))  # fmt: skip
    theory = {f.name: getattr(check, f.name) for f in dataclasses.fields(NetworkCheck)}
    return MeasuredNetwork(
        **theory,
        run=tuple(run.paths),
        mode=t["mode"],
        worst_receiver=worst["receiver"],
        sentences=tuple(t["sentences"]),
    )


def step_lines(run: RunData) -> list[str]:
    """Per step of a real-time record, its timing in one line (the replay's status panel):
    the links whose packet of the step was late or held, the agents that missed the step;
    "" at a step where nothing was late or missed, and everywhere in a lockstep record."""
    if not is_realtime(run):
        return [""] * run.steps
    late: list[list[str]] = [[] for _ in range(run.steps)]
    missed: list[list[str]] = [[] for _ in range(run.steps)]
    fates, steps = fates_of(run)
    code = np.array([f in (LATE, HELD) for f in FATES])
    rows = np.flatnonzero((fates.step < run.steps) & code[fates.fate])
    cols = (getattr(fates, c)[rows].tolist() for c in ("step", "sender", "receiver", "used"))
    for k, s, r, used in zip(*cols, strict=True):
        late[k].append(f"{s}→{r}" + ("" if used == NONE else f" (used at {used})"))
    rows = np.flatnonzero((steps.step < run.steps) & steps.missed)
    for k, a in zip(steps.step[rows].tolist(), steps.agent[rows].tolist(), strict=True):
        missed[k].append(str(a))
    out = []
    for k in range(run.steps):
        parts = []
        if late[k]:
            parts.append("late " + ", ".join(sorted(late[k])))
        if missed[k]:
            parts.append("missed by agent " + ", ".join(missed[k]))
        out.append(f"**timing at step {k}**: " + "; ".join(parts) if parts else "")
    return out
