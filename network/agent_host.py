"""The agent host process: one or more :class:`testudo.agents.core.AgentCore` over Zenoh.

Per step k, exactly in testudo.agents.simulate.run_once's order (so states match bit for bit):
wait until the clock allows k (clock/tick), `sense()` every hosted agent and publish their
packets {k, x^_i(k|k), u_i(k-1)} as ONE batch on names.packets (testudo.model.messages.PacketBatch;
a process of one agent puts a batch of one); wait for the process's inbox batch of step k
from the proxy (per hosted follower the delivered packets, and the dropped or missing
senders, which the predictor (7)-(8) fills in; "lost" ones are left out of (9));
`act(delivered)` -> u_i(k) by (9); `advance()`. The state records of step k go out as one
batch right after the packets of step k+1 (or before waiting for the clock): off the
sequential path of a step. One message per process and stream is what lets N = 1000 run at
10 steps/s (docs/performance.md): a step was 3,000 messages. The leader has no in-edges and
gets no inbox. A process subscribes to nothing of other agents: only to its own inbox
batches, the tick, and the run's liveliness tokens (the proxy's and the hub's tell it when to
resend).

Faults: when the proxy's token comes back after going away (a restarted proxy), and when any
token comes back after the hub's death (network/reconnect.py), the packets and state records
of the last RESEND steps are put again (marked as copies: the proxy ignores those it does not
need, the recorder those it has). An inbox of a step already done (sent twice around a proxy
restart) is ignored. A restarted agent (`resume`: its last state records) joins, from those
records (AgentCore.restore), at the first step the clock allows whose inboxes it will get; if
the proxy finished that step meanwhile, the agent runs the inboxes it got while down and the
proxy waits for it again from the step it is collecting (network/proxy.py).

Real time: when the clock's tick names a start (a real-time run), :meth:`AgentHost.run` hands
the steps to testudo.network.agent_realtime, which keeps the ticks on this process's own
clock; each inbox and tick is stamped with time.monotonic_ns() as it comes (the callback).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Mapping

import zenoh

from testudo.agents.core import AgentCore
from testudo.agents.packed import PackedCores
from testudo.logformat import names
from testudo.model.errors import MessageError
from testudo.model.messages import (
    Inbox,
    InboxBatch,
    Packet,
    PacketBatch,
    State,
    StateBatch,
    Tick,
    decode,
    encode,
)
from testudo.model.scenario import Scenario
from testudo.network.agent_realtime import run_realtime
from testudo.network.clock import LEAD
from testudo.network.handoff import Handoff
from testudo.network.reconnect import HubWatch, Resend
from testudo.network.role import Lifetime, declare_alive
from testudo.network.session import reliable_publisher

RESEND = 2 * LEAD  # steps of packets kept for a restarted proxy (agents run <= LEAD ahead)


class AgentHost:
    """Agents `ids` of scenario `sc` in one process, on an open session."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        sc: Scenario,
        ids: tuple[int, ...],
        life: Lifetime,
        *,
        resume: Mapping[int, State] | None = None,
    ) -> None:
        bad = [i for i in ids if not 0 <= i < len(sc.agents)]
        if bad or not ids or len(set(ids)) != len(ids):
            raise ValueError(f"agent ids {list(ids)}: use distinct ids in 0..{len(sc.agents) - 1}")
        self.sc, self.life = sc, life
        self.cores = [AgentCore(sc, i) for i in sorted(ids)]
        self.pack = PackedCores(self.cores)  # sense and advance of all at once (agents/packed)
        self._resume = dict(resume or {})
        self.session, self.run_id = session, run_id
        # (kind, payload, monotonic ns at receipt): the C hand-off. Not queue.SimpleQueue,
        # whose timed get can wait for ever when preempted (network/handoff.py): real time's
        # waits are sub-millisecond, on a loaded machine
        self._events: Handoff[tuple[str, bytes, int]] = Handoff()
        self._inbox: dict[int, dict[int, Inbox]] = {}  # step -> receiver -> its inbox
        self._allowed = -1
        self.tick: Tick | None = None  # the newest tick, and when it came (ns)
        self.tick_at = 0
        # real time: inbox batches and live commands go to these (agent_realtime)
        self.on_inbox: Callable[[InboxBatch, int], None] | None = None
        self.on_command: Callable[[bytes], None] | None = None
        self._step = 0  # the step being run: older inboxes are stale
        self.process = names.process_name(ids)
        self._followers = {c.id for c in self.cores if c.neighbours}
        self._out = Resend(2 * RESEND)  # batches of packets and of state records
        self._pub_packets = reliable_publisher(session, names.packets(run_id, self.process))
        self._pub_states = reliable_publisher(session, names.states(run_id, self.process))
        self._subs = [session.declare_subscriber(names.clock_tick(run_id), self._on_tick)]
        if self._followers:
            self._subs.append(
                session.declare_subscriber(names.inboxes(run_id, self.process), self._on_inbox)
            )
        self._subs.append(  # a live Stall (real time) is the agent process's to apply
            session.declare_subscriber(names.attack_control(run_id), self._on_command)
        )
        self.hub = HubWatch(session, run_id, lambda: self._events.put(("hub", b"", 0)))
        self._proxy_seen = self._proxy_gone = False
        self._subs.append(
            session.liveliness().declare_subscriber(
                names.alive(run_id, "proxy"), self._on_proxy, history=True
            )
        )
        # After the subscribers: whoever sees these tokens may publish to us.
        self._tokens = [declare_alive(session, run_id, f"agent/{c.id}") for c in self.cores]

    def _on_tick(self, sample: zenoh.Sample) -> None:
        self._events.put(("tick", sample.payload.to_bytes(), time.monotonic_ns()))

    def _on_inbox(self, sample: zenoh.Sample) -> None:
        self._events.put(("inbox", sample.payload.to_bytes(), time.monotonic_ns()))

    def _on_command(self, sample: zenoh.Sample) -> None:
        self._events.put(("command", sample.payload.to_bytes(), 0))

    def _on_proxy(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._proxy_gone = True
        elif self._proxy_seen and self._proxy_gone:
            self._events.put(("proxy", b"{}", 0))  # a new proxy: it missed what we sent
        self._proxy_seen = True

    def pump(self, timeout: float = 0.2) -> bool:
        """Handle one event (waiting at most `timeout` s); False when the process must stop."""
        try:
            kind, payload, at = self._events.get(timeout=timeout) if timeout > 0 else \
                self._events.get_nowait()  # fmt: skip
        except queue.Empty:
            return not self.life.done()
        if kind == "command":
            if self.on_command is not None:
                self.on_command(payload)
            return not self.life.done()
        if kind == "proxy" or (kind == "hub" and self.hub.resend_due()):
            self._out.again()
            return not self.life.done()
        if kind == "hub":
            return not self.life.done()
        try:
            if kind == "tick":
                self.tick, self.tick_at = decode(payload, Tick), at
                self._allowed = max(self._allowed, self.tick.step)
            else:
                batch = decode(payload, InboxBatch)
                if self.on_inbox is not None:
                    self.on_inbox(batch, at)
                elif batch.step >= self._step:
                    got = self._inbox.setdefault(batch.step, {})
                    for box in batch.inboxes:
                        if box.receiver in self._followers:
                            got[box.receiver] = box
        except MessageError:
            return True  # only the proxy and the clock may publish here (the ACL); never happens
        return not self.life.done()

    def _delivered(self, box: Inbox) -> list[Packet]:
        n, m = self.sc.dynamics.n, self.sc.dynamics.m
        return [p for p in box.packets if len(p.x_hat) == n and len(p.u_prev) == m]

    def _first_step(self) -> int | None:
        """0, or for a restarted agent the first step it can run (None: stopped): one the clock
        allows, after an inbox came for each hosted follower. The proxy sends a down agent its
        inboxes too, but the hub may learn of the inbox subscription after the tick's: an inbox
        before the first that came never comes (seen here, under load: a restarted agent
        waited for one until the run ended)."""
        if not self._resume:
            return 0
        need = self._followers
        while self._allowed < 0 or not need <= {r for b in self._inbox.values() for r in b}:
            if not self.pump():
                return None
        # after the newest inbox in hand: that step is done or nearly, a packet of it late
        k = max(self._allowed, max(self._inbox, default=-1) + 1)
        for old in [s for s in self._inbox if s < k]:
            del self._inbox[old]
        for c in self.cores:
            c.restore(self._resume[c.id], k)
        return k

    def pending(self) -> bool:
        """Whether an event is waiting to be handled."""
        return not self._events.empty()

    def run(self) -> bool:
        """Run every step; True when done, False when stopped early."""
        if not self._resume:
            while self._allowed < 0:
                if not self.pump():
                    return False
            if self.tick is not None and self.tick.start_ns is not None:
                return run_realtime(self)
        start = self._first_step()
        if start is None:
            return False
        records: list[State] = []  # of the step before, not yet published
        need = self._followers
        try:
            for k in range(start, self.sc.run.steps):
                self._step = k
                if self._allowed < k:
                    self._publish(records)  # we wait for the clock anyway
                while self._allowed < k:
                    if not self.pump():
                        return False
                batch = PacketBatch(k, self.pack.sense())
                self._out.put(self._pub_packets, encode(batch))
                # the records of step k-1 after the packets of step k: off the step's path
                self._publish(records)
                while not need <= self._inbox.get(k, {}).keys():
                    if not self.pump():
                        return False
                got = self._inbox.pop(k, {})
                records = self.pack.act(
                    [(self._delivered(got[c.id]), got[c.id].lost) if c.id in need else None
                     for c in self.cores]
                )  # fmt: skip
                self.pack.advance()
            return True
        finally:
            self._publish(records)  # stopped early too: a finished step stays on the record

    def _publish(self, records: list[State]) -> None:
        if records:
            self._out.put(self._pub_states, encode(StateBatch(records[0].step, list(records))))
        records.clear()

    def close(self) -> None:
        """Undeclare the hub watch, the agents' liveliness tokens and the subscribers."""
        self.hub.undeclare()
        for t in self._tokens:
            t.undeclare()
        for s in self._subs:
            s.undeclare()
