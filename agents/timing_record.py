"""A real-time record's timing: its replay (:class:`RecordedTiming`) and its check against the
timing model (:func:`fate_problems`, testudo.agents.timing).

Both take the record as columns (testudo.agents.fate_table; messages are taken too and
turned into columns), so that replaying or checking a long run holds no Python object per
message: the replay makes a step's messages when the loop reaches that step, and the checks
run over whole columns, listing what they find in record order.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from testudo.agents.delivery import Delivery
from testudo.agents.fate_table import FATES, NONE, FateTable, PairIndex, StepTable, repeats
from testudo.agents.timing import DROPPED, HELD, LATE, ON_TIME, StepTiming, Timing
from testudo.model.errors import RunFileError
from testudo.model.messages import AgentStep, AttackerSight, PacketFate
from testudo.model.scenario import Scenario


class RecordedTiming:
    """The fates of a record, replayed: who missed which step, and which packets each
    receiver's inbox held at each step (PacketFate.used). What was recorded, nothing drawn.

    The record is kept as columns (testudo.agents.fate_table, sorted once); a step's fates
    and agent steps become messages only when the loop asks for that step.

    Args:
        fates: the record's packet fates (a FateTable, or PacketFate messages).
        agent_steps: its agent steps (a StepTable, or AgentStep messages).
        steps: the steps replayed.
        sights: what the plug-in attackers saw (agents/plugin_sight.py).
    """

    def __init__(
        self,
        fates: FateTable | Iterable[PacketFate],
        agent_steps: StepTable | Iterable[AgentStep],
        steps: int,
        *,
        sights: Iterable[AttackerSight] = (),
    ) -> None:
        self.sights = tuple(sights)
        f, a = FateTable.of(fates), StepTable.of(agent_steps)
        used = f.used != NONE
        bad = np.flatnonzero(used & (f.used < f.step))
        if bad.size:
            b = f.row(int(bad[0]))
            raise RunFileError(
                f"fates: the packet of step {b.step} from {b.sender} to {b.receiver} "
                f"is used at the earlier step {b.used}"
            )
        self._agents = a.take(np.lexsort((a.agent, a.step)))  # by step, then agent
        at = np.where(used, f.used, f.step)  # the step whose record a fate goes with
        here = np.flatnonzero(at < steps)
        order = here[np.argsort(at[here], kind="stable")]
        self._fates, self._fate_at = f.take(order), at[order]
        self._left = f.take(at >= steps)
        u = np.flatnonzero(used)
        u = u[np.lexsort((f.step[u], f.sender[u], f.receiver[u], f.used[u]))]
        self._use = {c: getattr(f, c)[u] for c in ("used", "receiver", "sender", "step")}
        self.steps = steps

    def _agents_at(self, k: int) -> StepTable:
        lo, hi = np.searchsorted(self._agents.step, [k, k + 1])
        return self._agents.take(slice(lo, hi))

    def missed(self, k: int) -> frozenset[int]:
        """The agents that missed step k, as the record says.

        Args:
            k: the step.
        """
        a = self._agents_at(k)
        return frozenset(a.agent[a.missed].tolist())

    def step(self, k: int, offered: Mapping[int, Delivery], tau: np.ndarray | None) -> StepTiming:
        """Step k's timing as the record has it: what each receiver used, the
        packets' fates and the agents' steps.

        Args:
            k: the step.
            offered: {receiver: its delivery of step k} (only the receivers are read).
            tau: ignored: the record holds the outcome.
        """
        del tau  # the record holds the outcome
        u = self._use
        lo, hi = np.searchsorted(u["used"], [k, k + 1])
        receiver = u["receiver"][lo:hi]
        pairs = list(zip(u["sender"][lo:hi].tolist(), u["step"][lo:hi].tolist(), strict=True))
        use = {i: tuple(p for p, r in zip(pairs, receiver.tolist(), strict=True) if r == i)
               for i in offered}  # fmt: skip
        lo, hi = np.searchsorted(self._fate_at, [k, k + 1])
        return StepTiming(k, use, tuple(self._fates.take(slice(lo, hi))),
                          tuple(self._agents_at(k)))  # fmt: skip

    def finish(self) -> tuple[PacketFate, ...]:
        """The fates recorded after the last step (packets still in flight)."""
        return tuple(self._left)


def fate_problems(
    scenario: Scenario,
    fates: FateTable | Iterable[PacketFate],
    agent_steps: StepTable | Iterable[AgentStep],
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
    `period_ns`: the run's period when it is not the file's dt (`run --speed`). Each check
    runs over the columns (testudo.agents.fate_table) at once; the problems are listed in
    record order, as a pass over the messages would find them.
    """
    timing = Timing.of(scenario) if period_ns is None else Timing.with_period(scenario, period_ns)
    f, a = FateTable.of(fates), StepTable.of(agent_steps)
    f, a = f.take(f.step < steps), a.take(a.step < steps)
    out = _step_problems(a)
    at = PairIndex(a.step, a.agent)  # (step, agent) -> its last record
    k, i = (g.ravel() for g in np.meshgrid(np.arange(steps), scenario.agent_ids, indexing="ij"))
    none = at.find(k, i) < 0
    out += [f"agent {i}, step {k}: no AgentStep record"
            for k, i in zip(k[none].tolist(), i[none].tolist(), strict=True)]  # fmt: skip
    out += _packet_problems(f, a, at, timing)
    ks = np.arange(steps)
    for e in scenario.edges:
        row = at.find(ks, np.full(steps, e.sender))
        seen = np.zeros(steps, dtype=bool)
        seen[f.step[(f.sender == e.sender) & (f.receiver == e.receiver) & (f.step >= 0)]] = True
        for k in np.flatnonzero((row >= 0) & ~_of(a.missed, row, True) & ~seen).tolist():
            out.append(f"packet of step {k}, {e.sender} -> {e.receiver}: no fate")
    return out


def _of(col: np.ndarray, rows: np.ndarray, fill: object) -> np.ndarray:
    """col[rows], `fill` where a row is -1 (none)."""
    if not len(col):
        return np.full(len(rows), fill, dtype=col.dtype)
    return np.where(rows >= 0, col[np.maximum(rows, 0)], fill)


def _step_problems(a: StepTable) -> list[str]:
    """fate_problems' checks of each agent step, in record order."""
    twice = repeats(a.step, a.agent)
    begun, ended = a.begin_ns != NONE, a.end_ns != NONE
    computed = a.missed & (begun | ~a.overrun)
    outside = ~a.missed & (~begun | ~ended | (a.begin_ns > a.end_ns) | (a.begin_ns < a.tick_ns))
    out = []
    for r in np.flatnonzero(twice | computed | outside).tolist():
        who = f"agent {a.agent[r]}, step {a.step[r]}"
        if twice[r]:
            out.append(f"{who}: two AgentStep records")
        if computed[r]:
            out.append(f"{who}: missed, yet computed or no overrun")
        if outside[r]:
            out.append(f"{who}: its computation is not within its step")
    return out


def _packet_problems(f: FateTable, a: StepTable, at: PairIndex, timing: Timing) -> list[str]:
    """fate_problems' checks of each packet's fate against the agent steps, in record order."""
    on, late, dropped, held = (f.fate == FATES.index(x) for x in (ON_TIME, LATE, DROPPED, HELD))
    sender, receiver = at.find(f.step, f.sender), at.find(f.step, f.receiver)
    arrived, used = f.arrival_ns != NONE, f.used != NONE
    user = at.find(f.used, f.receiver)
    user_begin = _of(a.begin_ns, user, NONE)
    checks = {
        "two fates": repeats(f.step, f.sender, f.receiver),
        "its sender missed that step": _of(a.missed, sender, False),
        "deadline": (receiver >= 0)
        & (f.deadline_ns != _of(a.tick_ns, receiver, 0) + timing.deadline_ns),
        "arrived": (dropped | held) & (arrived | used),
        "match": (on | late) & (~arrived | ((f.arrival_ns <= f.deadline_ns) != on)),
        "late rule": used & (f.used != f.step) & ((timing.late != "use") | (f.used < f.step)),
    }
    checks["did not run"] = used & ~checks["late rule"] & ((user < 0) | _of(a.missed, user, True))
    checks["before"] = (used & ~checks["late rule"] & ~checks["did not run"] & arrived
                        & (user_begin != NONE) & (f.arrival_ns > user_begin))  # fmt: skip
    checks["not used"] = ~used & on & (receiver >= 0) & ~_of(a.missed, receiver, True)
    out = []
    for r in np.flatnonzero(np.logical_or.reduce(list(checks.values()))).tolist():
        g = f.row(r)
        where = f"packet of step {g.step}, {g.sender} -> {g.receiver}"
        text = {
            "two fates": "two fates",
            "its sender missed that step": "its sender missed that step",
            "deadline": f"deadline {g.deadline_ns} is not the receiver's tick + "
            f"{timing.deadline_ns} ns",
            "arrived": f"{g.fate}, yet it arrived or was used",
            "match": f"{g.fate} does not match its arrival and deadline",
            "late rule": f"used at step {g.used} under late = {timing.late!r}",
            "did not run": f"used at step {g.used}, when its receiver did not run",
            "before": f"used at step {g.used} before it arrived",
            "not used": "on time to a running receiver, yet not used",
        }
        out += [f"{where}: {text[name]}" for name, hit in checks.items() if hit[r]]
    return out
