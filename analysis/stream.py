"""A run's arrays built as its messages stream past: one pass, running state, no object kept.

The reader (testudo.analysis.reader) hands each decoded message to :class:`RunStream` and
drops it. The numbers go straight into arrays [step, agent, component] preallocated for the
run's steps (the "run" metadata's `steps`, or a window's length) and grown by half when a
record holds more; states and packets are gathered a block at a time and written with one
vectorised assignment per block, in message order, so that a step recorded twice keeps its
last copy as before. What needs every message keeps running state: the proxy's counts and
attack flags per step, every packet's fate and delay from the inboxes (the late fates), the
drops, deceptions and detector verdicts (the burst audit and the detector's scores read
those), the fault models' hits.

The run is then cut to its complete steps T (every agent's state and the proxy's record in):
what an inbox of a step >= T said is not part of the run. That happens only in a salvaged or
unfinished record; there :meth:`RunStream.reset_inboxes` clears the inbox state so that the
reader can pass over the inboxes once more, up to T.

A window [lo, hi) keeps only the messages of its steps, at rows k - lo: it reads as the run
would have read had it been those steps alone (a packet still on its way at hi is in flight).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from testudo.model.messages import Inbox, Packet, ProxyStep, State, vector
from testudo.model.scenario import Scenario

BLOCK = 256  # states or packets of one agent gathered before they go into the arrays


class RunStream:
    """The running state of one read of a run (see the module docstring).

    Args:
        sc: the recorded scenario (its agents, dimensions and edges size the arrays).
        capacity: the steps to preallocate (grown by half when a message is beyond).
        window: (lo, hi) to keep only steps lo..hi-1, or None for every step.
    """

    def __init__(self, sc: Scenario, capacity: int, window: tuple[int, int] | None) -> None:
        self.sc = sc
        self.A, self.n, self.m = len(sc.agents), sc.dynamics.n, sc.dynamics.m
        self.E = len(sc.edges)
        self.lo, self.hi = window if window is not None else (0, None)
        self.cap = max(1, capacity if window is None else window[1] - window[0])
        self.edge_index = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
        A, n, m, cap = self.A, self.n, self.m, self.cap
        self.have = np.zeros((cap, A + 1), dtype=bool)  # column A: proxy/step
        self.x = np.full((cap, A, n), np.nan)
        self.z, self.x_hat = np.full_like(self.x, np.nan), np.full_like(self.x, np.nan)
        self.u = np.full((cap, A, m), np.nan)
        self.attacked = np.zeros((cap, A), dtype=bool)
        self.counts = np.zeros((cap, 4), dtype=int)
        self.pk_x = np.full((cap, A, n), np.nan)
        self.pk_u = np.full((cap, A, m), np.nan)
        self.pk_count = np.zeros((cap, A), dtype=np.int32)
        self.log_ns = np.zeros(cap, dtype=np.int64)
        self.top = -1  # the last step (row) with a state or a proxy record
        self.any_state = False
        self.verdicts: list[tuple[int, int, int, int, float | None, bool]] = []
        self.hits: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
        self.clipped: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
        self._states: list[list[State]] = [[] for _ in range(A)]
        self._packets: list[list[Packet]] = [[] for _ in range(A)]
        self.reset_inboxes()

    def reset_inboxes(self) -> None:
        """Forget what the inboxes said (before a second pass over them, up to T)."""
        self.fate = np.full((self.cap, self.E), -1, dtype=np.int8)
        self.delay = np.full((self.cap, self.E), -1, dtype=np.int16)
        self.drops: list[tuple[int, int, int, tuple[str, ...]]] = []
        self.deceived: list[tuple[int, int, int, tuple[str, ...], int | None]] = []
        self.last_inbox = -1

    def _row(self, step: int) -> int | None:
        """The row of `step` (growing the arrays to hold it), or None outside the window."""
        k = step - self.lo
        if k < 0 or (self.hi is not None and step >= self.hi):
            return None
        if k >= self.cap:
            self._grow(max(k + 1, self.cap + self.cap // 2))
        return k

    def _grow(self, cap: int) -> None:
        self._flush()
        for name in ("have", "x", "z", "x_hat", "u", "attacked", "counts", "pk_x", "pk_u",
                     "pk_count", "log_ns", "fate", "delay"):  # fmt: skip
            old = getattr(self, name)
            fill = np.nan if old.dtype.kind == "f" else (-1 if name in ("fate", "delay") else 0)
            new = np.full((cap, *old.shape[1:]), fill, dtype=old.dtype)
            new[: self.cap] = old
            setattr(self, name, new)
        self.cap = cap

    def state_of(self, i: int, o: State) -> None:
        """A state on agent i's channel (the channel names the agent, as before)."""
        if not 0 <= i < self.A or self._row(o.step) is None:
            return
        self.any_state = True
        self.verdicts.extend((i, v.sender, v.step - self.lo, v.age, v.statistic, v.accepted)
                             for v in o.verdicts)  # fmt: skip
        buf = self._states[i]
        buf.append(o)
        if len(buf) >= BLOCK:
            self._flush_states(i)

    def states_of(self, i: int, objs: list[State]) -> None:
        """Several states on agent i's channel, in order (as :meth:`state_of` each)."""
        if not 0 <= i < self.A:
            return
        objs, lo = self._inside(objs), self.lo
        if not objs:
            return
        self.any_state = True
        for o in objs:
            if o.verdicts:
                self.verdicts.extend((i, v.sender, v.step - lo, v.age, v.statistic, v.accepted)
                                     for v in o.verdicts)  # fmt: skip
        buf = self._states[i]
        buf.extend(objs)
        if len(buf) >= BLOCK:
            self._flush_states(i)

    def packets_of(self, i: int, objs: list[Packet]) -> None:
        """Several packets of sender i, in order (as :meth:`packet_of` each)."""
        if not 0 <= i < self.A:
            return
        objs = self._inside(objs)
        if not objs:
            return
        buf = self._packets[i]
        buf.extend(objs)
        if len(buf) >= BLOCK:
            self._flush_packets(i)

    def _inside(self, objs: list) -> list:
        """The messages of steps in the window (all of steps >= 0 without one), the arrays
        grown to hold the last of them."""
        steps = [o.step for o in objs]
        lo, hi = self.lo, self.hi
        if min(steps) < lo or (hi is not None and max(steps) >= hi):
            objs = [o for o in objs if lo <= o.step and (hi is None or o.step < hi)]
            if not objs:
                return objs
            steps = [o.step for o in objs]
        self._row(max(steps))
        return objs

    def packet_of(self, i: int, o: Packet) -> None:
        """What sender i put on the wire at its step."""
        if not 0 <= i < self.A or self._row(o.step) is None:
            return
        buf = self._packets[i]
        buf.append(o)
        if len(buf) >= BLOCK:
            self._flush_packets(i)

    def proxy_step(self, o: ProxyStep, log_ns: int) -> None:
        """The proxy's record of one step: counts, attack flags, the fault models' hits."""
        k = self._row(o.step)
        if k is None:
            return
        self.have[k, self.A] = True
        self.top = max(self.top, k)
        self.attacked[k, o.attacked] = True
        self.counts[k] = (o.sent, o.dropped, o.delivered, o.in_flight)
        self.log_ns[k] = log_ns
        for name, units in o.hits.items():
            self.hits.setdefault(name, []).extend((k, tuple(u)) for u in units)
        for name, units in o.clipped.items():
            self.clipped.setdefault(name, []).extend((k, tuple(u)) for u in units)

    def inbox_of(self, r: int, o: Inbox, limit: int | None = None) -> None:
        """Receiver r's inbox of one step: the fates of the packets it was sent (`limit`: the
        second pass keeps only inboxes of rows below it)."""
        if not 1 <= r < self.A:
            return
        k = self._row(o.step)
        if k is None or (limit is not None and k >= limit):
            return
        self.last_inbox = max(self.last_inbox, k)
        lo, edge, fate, delay = self.lo, self.edge_index, self.fate, self.delay
        self.deceived.extend((r, d.sender, d.step - lo, tuple(d.attacks), d.source)
                             for d in o.deceived if d.step >= lo)  # fmt: skip
        for d in o.delayed:  # in flight until an inbox says otherwise
            fate[k, edge[(d.sender, r)]] = 2
        for p in o.packets:
            e = edge[(p.sender, r)]
            if p.step >= lo:
                fate[p.step - lo, e], delay[p.step - lo, e] = 1, o.step - p.step
        if o.drops:
            for d in o.drops:
                e = edge[(d.sender, r)]
                if d.step >= lo:
                    fate[d.step - lo, e] = 0
                    self.drops.append((d.step - lo, e, k, tuple(d.by)))
        else:  # a record of before the fault models: the dropped packets are of step k
            for s in o.dropped:
                fate[k, edge[(s, r)]] = 0
                self.drops.append((k, edge[(s, r)], k, ()))

    def _flush_states(self, i: int) -> None:
        objs = self._states[i]
        if not objs:
            return
        k = np.fromiter((o.step for o in objs), int, len(objs)) - self.lo
        self.have[k, i] = True
        self.top = max(self.top, int(k.max()))
        self.x[k, i] = vector([o.x for o in objs])
        self.z[k, i] = vector([o.z for o in objs])
        self.x_hat[k, i] = vector([o.x_hat for o in objs])
        self.u[k, i] = vector([o.u for o in objs])
        objs.clear()

    def _flush_packets(self, i: int) -> None:
        objs = self._packets[i]
        if not objs:
            return
        k = np.fromiter((o.step for o in objs), int, len(objs)) - self.lo
        np.add.at(self.pk_count[:, i], k, 1)
        self.pk_x[k, i] = vector([o.x_hat for o in objs])
        self.pk_u[k, i] = vector([o.u_prev for o in objs])
        objs.clear()

    def _flush(self) -> None:
        for i in range(self.A):
            self._flush_states(i)
            self._flush_packets(i)

    def complete_steps(self) -> tuple[int, int]:
        """(T, top): the complete steps and the steps recorded at all (rows)."""
        self._flush()
        top = self.top + 1
        missing = np.flatnonzero(~self.have[:top].all(axis=1))
        return (int(missing[0]) if missing.size else top), top

    def arrays(self, T: int) -> dict[str, Any]:
        """The run's fields cut to its T complete steps (RunData's names)."""
        c = self.counts
        return {
            "steps": T, "x": self.x[:T], "z": self.z[:T], "x_hat": self.x_hat[:T],
            "u": self.u[:T], "attacked": self.attacked[:T], "sent": c[:T, 0],
            "dropped": c[:T, 1], "delivered": c[:T, 2], "in_flight": c[:T, 3],
            "fate": self.fate[:T], "delay": self.delay[:T], "drops": tuple(sorted(self.drops)),
            "model_hits": {n: sorted(h for h in v if h[0] < T) for n, v in self.hits.items()},
            "model_clipped": {
                n: sorted(h for h in v if h[0] < T) for n, v in self.clipped.items()
            },
            "packet_x_hat": self.pk_x[:T], "packet_u_prev": self.pk_u[:T],
            "packets_sent": self.pk_count[:T].sum(axis=0).astype(int),
            "step_log_ns": self.log_ns[:T], "deceived": tuple(sorted(self.deceived)),
            "verdicts": tuple(sorted(v for v in self.verdicts if v[2] < T)),
        }  # fmt: skip
