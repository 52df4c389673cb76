"""What a record's writer counts as it writes: the end-of-run summary without a second read.

The recorder (and `simulate --record`) feeds every message it writes to a :class:`RecordTally`
and, before it finishes the file, puts the tally in the last segment's metadata (TALLY_METADATA):

- `messages`: the messages on testudo's channels (testudo.analysis.reader's count);
- `complete_steps`: T, the steps 0..T-1 for which every agent's state and the proxy's step
  record are in (the reader's rule), and `last_states`: the agents' state records of step T-1;
- `sent`, `dropped`, `delivered`: the proxy's running sums over its step records;
- in real time, `fates_passed`, `fates_late` (testudo.agents.timing.late_rate over every fate),
  `missed_steps` (the agent steps marked missed), `overruns` (those that overran, not missed)
  and `testbed_latency`: a :class:`LatencyHistogram` of every stamped packet's trip less the
  attack's hold (testudo.analysis.hops), so that its p50 and p99 need no second read;
- `proxy_summary`: the proxy's end-of-run report as it was put.

A step's messages may come out of order (agents run ahead), so the tally keeps the steps not
yet complete and the state records of each: at most PENDING_MAX steps, a bound that no
lockstep run reaches (the clock lets agents run a few dozen steps ahead). Past it (a step
that never completes: an agent that died and rejoined later) the tally stops counting steps,
says so (`complete_steps` null), and the summary reads the record instead; so it does after a
message that does not decode as its type (the reader stops there).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import msgspec

from testudo.logformat import names
from testudo.logformat.mcap_summary import read_summary
from testudo.model.messages import AgentStep, PacketFate, ProxyStep

TALLY_METADATA = "record_tally"
PENDING_MAX = 4096
_STEP = re.compile(rb'\{"step":(-?[0-9]+)[,}]')
_LATE = ("late", "held")  # testudo.agents.timing's LATE and HELD
_DROPPED = "dropped"


class LatencyHistogram:
    """Latencies in ns, counted in log-spaced bins (PER_OCTAVE a doubling): a quantile to
    within about 0.5 % in memory bounded by the range (a few thousand bins), not the count."""

    PER_OCTAVE = 64

    def __init__(self, counts: dict[int, int] | None = None) -> None:
        self.counts: dict[int, int] = dict(counts or {})

    def add(self, ns: int) -> None:
        """One latency (ns); zero and below (clocks of two hosts) count in bin 0."""
        b = 0 if ns <= 1 else 1 + int(math.log2(ns) * self.PER_OCTAVE)
        self.counts[b] = self.counts.get(b, 0) + 1

    def quantile_ms(self, q: float) -> float | None:
        """The q-th percentile (0..100) in ms, as numpy's linear one over the bins' geometric
        middles; None if empty."""
        total = sum(self.counts.values())
        if not total:
            return None
        rank = q / 100 * (total - 1)
        lo = math.floor(rank)
        a, b = self._at(lo), self._at(min(lo + 1, total - 1))
        return (a + (b - a) * (rank - lo)) / 1e6

    def _at(self, index: int) -> float:
        """The index-th smallest latency (ns), at its bin's geometric middle."""
        seen = 0
        for b in sorted(self.counts):
            seen += self.counts[b]
            if seen > index:
                return 0.0 if b == 0 else 2 ** ((b - 0.5) / self.PER_OCTAVE)
        raise IndexError(index)

    def to_json(self) -> str:
        """The bins' counts as a JSON object, bin -> count (read back by :meth:`from_json`)."""
        return json.dumps({str(b): c for b, c in sorted(self.counts.items())})

    @classmethod
    def from_json(cls, text: str) -> LatencyHistogram:
        """The histogram that :meth:`to_json` wrote as `text`."""
        return cls({int(b): c for b, c in json.loads(text).items()})


def testbed_ns(f: PacketFate) -> int | None:
    """A stamped packet's trip less the attack's hold (testudo.analysis.hops); None unstamped."""
    if None in (f.arrival_ns, f.proxy_in_ns, f.proxy_out_ns, f.hold_ns):
        return None
    return f.arrival_ns - f.sent_ns - f.hold_ns


class RecordTally:
    """The running counts of one record (see the module docstring).

    Args:
        run_id: the run whose keys are counted.
        agents: the scenario's number of agents.
    """

    def __init__(self, run_id: str, agents: int) -> None:
        self.run_id, self.agents = run_id, agents
        self.messages = 0
        self.complete: int | None = 0
        self.sent = self.dropped = self.delivered = 0
        self.passed = self.late = self.missed = self.overruns = 0
        self.latency = LatencyHistogram()
        self.summary: bytes | None = None
        self.last_states: dict[int, bytes] = {}
        self._full = (1 << (agents + 1)) - 1  # bit i: agent i's state, bit `agents`: the proxy
        self._pending: dict[int, int] = {}
        self._states: dict[int, dict[int, bytes]] = {}
        self._kinds: dict[str, tuple[str, int]] = {}

    def _kind(self, key: str) -> tuple[str, int]:
        found = self._kinds.get(key)
        if found is None:
            found = ("", -1)
            try:
                run_id, parts = names.parse(key)
            except ValueError:
                run_id, parts = "", ()
            if run_id:
                found = ("message", -1)
                if key == names.proxy_step(run_id):
                    found = ("step", self.agents)
                elif key == names.proxy_summary(run_id):
                    found = ("summary", -1)
                elif len(parts) == 3 and parts[0] == "agent" and parts[1].isdigit():
                    i = int(parts[1])
                    if parts[2] in ("state", "fate", "timing") and i < self.agents:
                        found = (parts[2], i)
            self._kinds[key] = found
        return found

    def feed(self, key: str, payload: bytes) -> None:
        """One message written on `key` (derived and foreign topics are not counted)."""
        kind, i = self._kind(key)
        if not kind:
            return
        self.messages += 1
        try:
            self._count(kind, i, payload)
        except msgspec.DecodeError:  # the reader stops at such a message: so must the summary
            self._give_up()

    def _count(self, kind: str, i: int, payload: bytes) -> None:
        if kind in ("state", "step"):
            m = _STEP.match(payload)
            if m is not None:
                if kind == "step":
                    step = msgspec.json.decode(payload, type=ProxyStep)
                    self.sent += step.sent
                    self.dropped += step.dropped
                    self.delivered += step.delivered
                self._have(int(m.group(1)), i, payload if kind == "state" else None)
        elif kind == "fate":
            f = msgspec.json.decode(payload, type=PacketFate)
            if f.fate != _DROPPED:
                self.passed += 1
                self.late += f.fate in _LATE
            ns = testbed_ns(f)
            if ns is not None:
                self.latency.add(ns)
        elif kind == "timing":
            a = msgspec.json.decode(payload, type=AgentStep)
            self.missed += a.missed
            self.overruns += a.overrun and not a.missed
        elif kind == "summary":
            self.summary = payload

    def _have(self, step: int, i: int, state: bytes | None) -> None:
        if self.complete is None or step < self.complete:
            return
        mask = self._pending.get(step, 0) | (1 << i)
        self._pending[step] = mask
        if state is not None:
            self._states.setdefault(step, {})[i] = state
        while self._pending.get(self.complete) == self._full:
            del self._pending[self.complete]
            self.last_states = self._states.pop(self.complete, {})
            self.complete += 1
        if len(self._pending) > PENDING_MAX:
            self._give_up()  # unbounded otherwise: the summary reads the record

    def _give_up(self) -> None:
        self.complete = None
        self._pending.clear()
        self._states.clear()
        self.last_states = {}

    def metadata(self) -> dict[str, str]:
        """The tally as MCAP metadata (string values, JSON where not a string)."""
        states = [self.last_states[i].decode() for i in sorted(self.last_states)]
        out = {
            "messages": self.messages, "complete_steps": self.complete,
            "sent": self.sent, "dropped": self.dropped, "delivered": self.delivered,
            "fates_passed": self.passed, "fates_late": self.late, "missed_steps": self.missed,
            "overruns": self.overruns,
        }  # fmt: skip
        meta = {k: json.dumps(v) for k, v in out.items()}
        meta["last_states"] = "[" + ",".join(states) + "]"
        meta["proxy_summary"] = "" if self.summary is None else self.summary.decode()
        meta["testbed_latency"] = self.latency.to_json()
        return meta


def file_metadata(path: str | Path) -> dict[str, dict[str, str]] | None:
    """Every metadata record of a finished file by name (read through its summary section, no
    message and no chunk index kept), or None for a file without a summary (cut short)."""
    summary = read_summary(path)
    return None if summary is None else {name: data for name, data in summary.metadata}
