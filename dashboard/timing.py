"""The timing panel of a real-time run: the period, each agent's late rate and overruns.

Transport-free, as testudo.dashboard.store is: the live dashboard feeds it the PacketFate and
AgentStep records (testudo.model.messages, docs/realtime.md) from Zenoh callbacks, the replay
feeds it a record's fate and timing channels, and both read a :class:`TimingView` up to a step.

- The period is the slope of an agent's tick times over its steps, (t_b - t_a) / (b - a),
  over the last `window` steps it reported; the panel shows the median over agents, beside dt
  (the model's period; `--speed` makes the real one shorter). A tick time is the schedule the
  agent keeps (tick k at t0 + k P on its own clock), not when it woke, so this is the period
  the run keeps. The measured period is the same slope over the times the computations began
  (a process's real wake-ups), median over agents: a host that falls behind its schedule
  shows a measured period above the kept one. What the timing really did also shows in the
  late rates and in `wait_ms`, when u(k) was computed after the tick (the leader's: how late
  its process woke).
- Agent i's late rate is the share of its in-packets that the attack did not drop and that came
  after i's deadline, or never (fates late and held), over every packet seen and over the
  packets of the last `window` steps. Dropped packets are the attack's, not the network's.
- Overruns and missed steps are counted from i's AgentStep records (a missed step is an
  overrun too: the process was frozen).

Counts are kept per step in a ring of `history` steps and in running totals, so that a view up
to step K is the totals less the ring's steps after K: exact for a replay, whose ring holds the
whole record, and for the live view, which reads up to the newest step.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np

from testudo.model.messages import AgentStep, PacketFate
from testudo.model.scenario import Scenario

WINDOW = 50  # steps of the "recent" figures
# Per (step, receiver): packets, late (late or held), dropped (by an attack).
_PACKETS, _LATE, _DROPPED = range(3)
# Per (step, agent): the step's record came, missed, overrun.
_SEEN, _MISSED, _OVERRUN = range(3)


@dataclasses.dataclass(frozen=True)
class AgentTiming:
    """One agent's row of the panel (rates are NaN where no packet counts)."""

    agent: int
    packets: int  # in-packets with a fate
    late: int  # late or held
    dropped: int  # dropped by an attack
    late_rate: float  # late / (packets - dropped)
    recent_late_rate: float  # the same over the packets of the last `window` steps
    steps: int  # AgentStep records
    missed: int
    overruns: int
    wait_ms: float | None  # median of begin - tick over the recent computed steps


@dataclasses.dataclass(frozen=True)
class TimingView:
    """What the panel shows, up to step `upto`."""

    mode: str  # "lockstep" | "realtime"
    dt_ms: float  # the scenario's period, dt
    period_ms: float | None  # from the tick times (None: too few steps)
    measured_ms: float | None  # from the times the computations began (None: too few)
    deadline: float
    late: str
    clock: str | None
    upto: int  # newest step counted, -1 before any record
    window: int
    fates: int  # PacketFate records counted
    agent_steps: int  # AgentStep records counted
    agents: tuple[AgentTiming, ...]
    # the testbed's own latency (trip less the attack's hold, ms), p50 and p99 over the last
    # TRIPS stamped packets up to `upto`; None without stamps (a virtual or an older record)
    testbed_ms: tuple[float, float] | None = None


TRIPS = 4096  # the stamped packets the panel's testbed latency is taken over


class TimingTally:
    """Counts of the fates and agent steps of a run (thread-safe)."""

    def __init__(self, scenario: Scenario, *, history: int = 2000, window: int = WINDOW) -> None:
        self.scenario, self.history, self.window = scenario, history, window
        n = len(scenario.agents)
        self._lock = threading.Lock()
        self._slot_step = np.full(history, -1, dtype=np.int64)
        self._fates = np.zeros((history, n, 3), dtype=np.int64)
        self._steps = np.zeros((history, n, 3), dtype=np.int64)
        self._tick = np.full((history, n), np.nan)  # ms on the record's clock
        self._wait = np.full((history, n), np.nan)  # begin - tick, ms
        self._begin = np.full((history, n), np.nan)  # ms on the record's clock
        self._fate_total = np.zeros((n, 3), dtype=np.int64)
        self._step_total = np.zeros((n, 3), dtype=np.int64)
        self._trip = np.full(TRIPS, np.nan)  # testbed latency (ms) of the newest stamped packets
        self._trip_step = np.full(TRIPS, -1, dtype=np.int64)
        self._trips = 0
        self._latest = -1
        self.clock: str | None = None
        self.records = 0  # fates and agent steps counted (the dashboard's redraw trigger)

    def _slot(self, step: int) -> int:
        """The ring slot of `step`, cleared when it held an older step (lock held)."""
        s = step % self.history
        if self._slot_step[s] != step:
            if self._slot_step[s] > step:
                return -1  # older than the ring: counted in the totals only
            self._slot_step[s] = step
            self._fates[s] = self._steps[s] = 0
            self._tick[s] = self._wait[s] = self._begin[s] = np.nan
        return s

    def on_fate(self, msg: PacketFate) -> None:
        """The fate of one packet to `msg.receiver` (names.packet_fate)."""
        if msg.step < 0 or not 0 <= msg.receiver < len(self.scenario.agents):
            return
        r = msg.receiver
        kind = _DROPPED if msg.fate == "dropped" else _LATE if msg.fate in ("late", "held") else -1
        with self._lock:  # plain item increments: a callback allocates nothing
            self._fate_total[r, _PACKETS] += 1
            if kind >= 0:
                self._fate_total[r, kind] += 1
            s = self._slot(msg.step)
            if s >= 0:
                self._fates[s, r, _PACKETS] += 1
                if kind >= 0:
                    self._fates[s, r, kind] += 1
            if msg.arrival_ns is not None and msg.hold_ns is not None:
                t = self._trips % TRIPS
                self._trip[t] = (msg.arrival_ns - msg.sent_ns - msg.hold_ns) / 1e6
                self._trip_step[t] = msg.step
                self._trips += 1
            self._latest = max(self._latest, msg.step)
            self.clock = msg.clock
            self.records += 1

    def on_step(self, msg: AgentStep) -> None:
        """Agent `msg.agent`'s step in time (names.agent_step)."""
        if msg.step < 0 or not 0 <= msg.agent < len(self.scenario.agents):
            return
        a, missed, over = msg.agent, int(msg.missed), int(msg.overrun or msg.missed)
        with self._lock:
            total = self._step_total[a]
            total[_SEEN] += 1
            total[_MISSED] += missed
            total[_OVERRUN] += over
            s = self._slot(msg.step)
            if s >= 0:
                row = self._steps[s, a]
                row[_SEEN] += 1
                row[_MISSED] += missed
                row[_OVERRUN] += over
                self._tick[s, a] = msg.tick_ns / 1e6
                if msg.begin_ns is not None:
                    self._wait[s, a] = (msg.begin_ns - msg.tick_ns) / 1e6
                    self._begin[s, a] = msg.begin_ns / 1e6
            self._latest = max(self._latest, msg.step)
            self.clock = msg.clock
            self.records += 1

    def view(self, upto: int | None = None, *, period_ms: float | None = None) -> TimingView:
        """The panel's figures over the steps up to `upto` (None: every step seen).

        `period_ms` is the period the run was set to (a record's metadata), shown when too few
        ticks came to measure one."""
        sc = self.scenario
        with self._lock:
            k = self._latest if upto is None else min(upto, self._latest)
            later = self._slot_step > k
            fates = self._fate_total - self._fates[later].sum(axis=0)
            steps = self._step_total - self._steps[later].sum(axis=0)
            recent = (self._slot_step >= 0) & ~later & (self._slot_step > k - self.window)
            recent_fates = self._fates[recent].sum(axis=0)
            ticks, waits = self._tick[recent], self._wait[recent]
            begins = self._begin[recent]
            trips = self._trip[(self._trip_step >= 0) & (self._trip_step <= k)]
            order = np.argsort(self._slot_step[recent])
            step_of = self._slot_step[recent][order]
            ticks, waits, begins = ticks[order], waits[order], begins[order]
            clock = self.clock
        rows = []
        periods = [p for a in sc.agents if (p := _slope(step_of, ticks[:, a.id])) is not None]
        measured = [p for a in sc.agents if (p := _slope(step_of, begins[:, a.id])) is not None]
        for a in sc.agents:
            i = a.id
            w = waits[:, i][~np.isnan(waits[:, i])]
            rows.append(
                AgentTiming(
                    agent=i,
                    packets=int(fates[i, _PACKETS]),
                    late=int(fates[i, _LATE]),
                    dropped=int(fates[i, _DROPPED]),
                    late_rate=_rate(fates[i]),
                    recent_late_rate=_rate(recent_fates[i]),
                    steps=int(steps[i, _SEEN]),
                    missed=int(steps[i, _MISSED]),
                    overruns=int(steps[i, _OVERRUN]),
                    wait_ms=float(np.median(w)) if len(w) else None,
                )
            )
        seen = int(fates[:, _PACKETS].sum()), int(steps[:, _SEEN].sum())
        realtime = sc.run.realtime or any(seen)
        kept = float(np.median(periods)) if periods else period_ms
        return TimingView(
            mode="realtime" if realtime else "lockstep",
            dt_ms=sc.run.dt * 1e3,
            period_ms=kept,
            measured_ms=float(np.median(measured)) if measured else None,
            deadline=sc.run.deadline,
            late=sc.run.late,
            clock=clock,
            upto=k,
            window=self.window,
            fates=seen[0],
            agent_steps=seen[1],
            agents=tuple(rows),
            testbed_ms=(float(np.percentile(trips, 50)), float(np.percentile(trips, 99)))
            if len(trips)
            else None,
        )


def _slope(steps: np.ndarray, times: np.ndarray) -> float | None:
    """(t_b - t_a) / (b - a) over the first and last step with a time (None: fewer than 2)."""
    have = ~np.isnan(times)
    if have.sum() < 2:
        return None
    ks, ts = steps[have], times[have]
    return float((ts[-1] - ts[0]) / (ks[-1] - ks[0]))


def _rate(row: np.ndarray) -> float:
    passed = row[_PACKETS] - row[_DROPPED]
    return float(row[_LATE] / passed) if passed else math.nan


def _pct(rate: float) -> str:
    return "-" if math.isnan(rate) else f"{100 * rate:.1f} %"


def render_timing(view: TimingView) -> str:
    """The panel's markdown: a header line and one row per agent (the leader hears nobody)."""
    if view.mode == "lockstep":
        return ("**timing** lockstep: every step waits for its packets, so none is late "
                "and no step overruns (the real-time controls are off)")  # fmt: skip
    period = "-" if view.period_ms is None else f"{view.period_ms:.3g} ms"
    measured = "-" if view.measured_ms is None else f"{view.measured_ms:.3g} ms"
    head = (
        f"**timing** real time · **period** {period} by the ticks, {measured} measured"
        f" (dt = {view.dt_ms:g} ms)"
        f" · **deadline** {view.deadline:g} of the period · **late packets** {view.late}"
        f" · clock {view.clock or '-'}"
    )
    if view.testbed_ms is not None:
        head += (f" · **testbed latency** p50 {view.testbed_ms[0]:.3g} ms, "
                 f"p99 {view.testbed_ms[1]:.3g} ms")  # fmt: skip
    if view.upto < 0:
        return head + "  \nno fates or agent steps yet"
    lines = [
        head + f"  \nup to step {view.upto}: {view.fates} packet fates, "
        f"{view.agent_steps} agent steps",
        "",
        f"| agent | late rate | last {view.window} steps | late / passed | overruns "
        "| missed steps | u(k) at (ms after tick) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in view.agents:
        wait = "-" if r.wait_ms is None else f"{r.wait_ms:.3g}"
        if r.packets:
            rates = f"{_pct(r.late_rate)} | {_pct(r.recent_late_rate)} | "
            rates += f"{r.late} / {r.packets - r.dropped}"
        else:
            rates = "- | - | -"
        lines.append(f"| {r.agent} | {rates} | {r.overruns} | {r.missed} | {wait} |")
    return "\n".join(lines)
