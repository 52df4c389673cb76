"""The attack proxy in real time: each packet forwarded as soon as its fate is decided.

The same proxy as network/proxy.py (the guard, the seeded AttackModel decided in step order
with the live commands applied first, delivery by testudo.agents.delivery.inbox), with one
change of schedule (docs/realtime.md): it does not wait for a step's other packets. A packet
batch that comes is decided packet by packet and receiver by receiver at once, and each
receiver process gets what is for it as one InboxBatch (an inbox per follower it hosts, with
the sender's `sent_ns`): the packet as the attack delivers it, or the word that the attack
dropped it. A latency attack ([[attack.latency]], drawn with testudo.agents.timing.LatencyDraw
in step order, one draw per model, edge and step, so a record replays) holds the packet that
long on the proxy's clock, and an [[attack.delay]] of tau steps tau periods more; nothing
else is held, and nothing is lost but what the attack drops. Each InboxBatch carries its
stamps (ns since tick 0 on this process's clock): when the packet batch came in (the
subscriber's callback), when the inbox batch was put, and the attack's hold in between.

Step k's proxy/step record goes out once every agent's packet of step k came, or CLOSE_PERIODS
periods after its first packet came, or once a packet of step k + CLOSE_PERIODS came, or
CLOSE_PERIODS periods after tick k + 1 (the clock's tick names tick 0; a step that every agent
missed, the last ones of a run on a machine that froze, gets its record too): a frozen
agent misses steps and sends nothing, and the proxy does not wait for it (nor fall behind the
agents when many steps miss packets: a packet beyond the guard's window would be refused).
After the last step it waits, at most TAIL_S, for every agent's packet of that step (what a
held-up sender still had on its way is forwarded, late, not lost without a fate), forwards
what it still holds (past the run's end: "held"), puts its
end word (an InboxBatch of step T, no inbox) to every process with followers, then the
summary. Live SwitchModel / TuneModel with a
latency model's name switch or retune that model from the next step decided; a live Stall
is the agent process's to apply (network/agent_realtime.py): the proxy only checks its agent.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import queue
import time
from collections.abc import Sequence

import msgspec
import zenoh

from testudo.agents.delivery import Delivery, inbox
from testudo.agents.timing import LatencyDraw, Timing, start_on_my_clock
from testudo.logformat import names
from testudo.model.errors import AttackerError, CommandError, MessageError
from testudo.model.messages import (
    Applied,
    AttackCommand,
    Inbox,
    InboxBatch,
    Packet,
    PacketBatch,
    Stall,
    SwitchModel,
    Tick,
    TuneModel,
    decode,
    encode,
)
from testudo.model.scenario import Scenario
from testudo.network.attacker_sight import SightChannel
from testudo.network.clock import boot_id
from testudo.network.proxy import Proxy, inbox_record, step_record
from testudo.network.reconnect import is_copy
from testudo.network.role import Lifetime
from testudo.network.session import express_publisher

CLOSE_PERIODS = 3
KEEP_STEPS = 32  # a packet of a closed step this recent is still forwarded (judged late there)
TAIL_S = 2.0  # after the last step closed, the longest wait for an agent's last packets


class RealtimeProxy(Proxy):
    """The proxy of a real-time run of period `period_ns` on an open session."""

    REALTIME = True

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        sc: Scenario,
        life: Lifetime,
        *,
        period_ns: int,
        processes: Sequence[Sequence[int]] | None = None,
    ) -> None:
        super().__init__(session, run_id, sc, life, processes=processes)
        for pub in self._pub_inbox.values():  # sent at once, not batched (session.py)
            pub.undeclare()
        self._pub_inbox = {P: express_publisher(session, names.inboxes(run_id, P))
                           for P in self._boxes}  # fmt: skip
        self.timing = Timing.with_period(self.sc, period_ns)
        self.latency = LatencyDraw(self.sc)
        self._lat: dict[int, list[int]] = {}  # step -> hold per edge (ns), in Links order
        self._edge = {p: e for e, p in enumerate(self.links.pairs)}
        self._first: dict[int, int] = {}  # step -> when its first packet came (ns)
        self._given: dict[int, list[Delivery]] = {}  # step -> its deliveries so far
        self._held: list[tuple[int, int, str, InboxBatch]] = []  # (due ns, seq, process, _)
        self._seq = itertools.count()
        self._close_ns = CLOSE_PERIODS * period_ns
        self._newest = -1  # the newest step a packet came for
        self._t0: int | None = None  # tick 0 on this process's clock (the clock's word)
        self._subs.append(session.declare_subscriber(names.clock_tick(run_id), self._on_tick))
        self._open = 0  # the oldest step whose record is not out yet
        self._batch_sent: int | None = None
        self._batch_in: int | None = None  # the batch's receipt, since tick 0 (None: no tick)
        self._now: dict[str, list[Inbox]] = {}
        self._last_step: dict[int, int] = {}  # per sender, the newest step of its packets
        self._sight = SightChannel(session, run_id, sc, self._events.put)  # plug-ins that see
        if self._sight.subscriber is not None:
            self._subs.append(self._sight.subscriber)

    def _on_packet(self, sample: zenoh.Sample) -> None:
        """The packet batch and the time it came in: the first hop's end."""
        kind = "copy" if is_copy(sample) else "packet"
        at = time.monotonic_ns()
        self._events.put((kind, str(sample.key_expr), sample.payload.to_bytes(), at))

    def _since_t0(self, ns: int) -> int | None:
        return None if self._t0 is None else ns - self._t0

    def _put_inboxes(self, process: str, batch: InboxBatch) -> None:
        """Put one InboxBatch, stamped with the time it goes out."""
        out = self._since_t0(time.monotonic_ns())
        stamped = msgspec.structs.replace(batch, proxy_out_ns=out)
        self._out.put(self._pub_inbox[process], encode(stamped))

    def _on_tick(self, sample: zenoh.Sample) -> None:
        try:
            tick = decode(sample.payload.to_bytes(), Tick)
        except MessageError:
            return  # only the clock publishes here (the ACL)
        if self._t0 is None and tick.start_ns is not None:
            self._t0 = start_on_my_clock(
                tick.start_ns,
                tick.sent_ns or tick.start_ns,
                time.monotonic_ns(),
                same_host=tick.boot == boot_id(),
            )

    # --- deciding ---------------------------------------------------------------------------

    def _decision(self, k: int):
        while self._next_decision <= k:
            j = self._next_decision
            self._apply_commands(j)
            try:
                d = self.model.decide(j, *self._sight.view(j, self._pending.get(j)))
            except AttackerError:
                self._close_before(j)  # the record keeps every step before the failing one
                raise
            self._decisions[j] = d
            ms = self.latency.ms(j)
            tau = [0] * len(ms) if d.tau is None else [int(t) for t in d.tau]
            P = self.timing.period_ns
            self._lat[j] = [round(v * 1e6) + t * P for v, t in zip(ms.tolist(), tau, strict=True)]
            self._next_decision += 1
        return self._decisions[k]

    def _apply_commands(self, k: int) -> None:
        """The live commands before step k: a latency model's by its name, a Stall checked
        (its agent applies it), the rest as in lockstep."""
        rest = []
        for raw in self._commands:
            try:
                cmd = decode(raw, AttackCommand)
            except MessageError:
                rest.append(raw)
                continue
            named = isinstance(cmd, SwitchModel | TuneModel) and cmd.model in self.latency.names
            if not (named or isinstance(cmd, Stall)):
                rest.append(raw)
                continue
            try:
                if isinstance(cmd, Stall):
                    if cmd.agent not in self._everyone:
                        raise CommandError(f"agent: {cmd.agent!r} is not an agent id")
                    continue  # applied (and recorded) by the agent's own process
                msg = Applied(k, self.latency.command(cmd))
            except CommandError as exc:
                msg = Applied(k, error=str(exc), raw=raw.decode(errors="replace"))
            self._pub_applied.put(encode(msg))
        self._commands = rest
        super()._apply_commands(k)

    def _take(self, key: str, payload: bytes, k: int, *, copy: bool = False,
              at_ns: int | None = None) -> None:  # fmt: skip
        """A batch (come in at `at_ns`): its packets decided at once, those of the last
        KEEP_STEPS closed steps too (a sender held up by a loaded machine: the receiver
        judges them late)."""
        try:
            self._batch_sent = decode(payload, PacketBatch).sent_ns
        except MessageError:
            self._batch_sent = None  # the guard refuses it
        self._batch_in = None if at_ns is None else self._since_t0(at_ns)
        super()._take(key, payload, max(self.start_step, k - KEEP_STEPS), copy=copy)
        sent = self._batch_sent
        for process, boxes in self._now.items():
            self._put_inboxes(process, InboxBatch(boxes[0].step, boxes, sent,
                                                  self._batch_in, hold_ns=0))  # fmt: skip
        self._now = {}

    def _accept(self, p: Packet) -> None:
        """Packet p decided for each of its receivers at once: forwarded now, or held."""
        now = time.monotonic_ns()
        closed = p.step < self._open  # its record is out: forwarded, not counted
        self._last_step[p.sender] = max(self._last_step.get(p.sender, -1), p.step)
        if not closed:
            self._pending.setdefault(p.step, {})[p.sender] = p
            self._first.setdefault(p.step, now)
            self._newest = max(self._newest, p.step)
        decision = self._decision(p.step)
        hold = self._lat[p.step]
        for r in self._hears[p.sender]:
            d = inbox(self.links, r, {p.sender: p}, decision)
            if not closed:
                self._given.setdefault(p.step, []).append(d)
            box = inbox_record(p.step, d, [], [])
            process, wait = self._home[r], hold[self._edge[(p.sender, r)]]
            if wait <= 0 or d.dropped:
                self._now.setdefault(process, []).append(box)
            else:
                batch = InboxBatch(p.step, [box], self._batch_sent, self._batch_in, hold_ns=wait)
                heapq.heappush(self._held, (now + wait, next(self._seq), process, batch))

    def _dispatch(self, event: tuple, k: int) -> None:
        """The lockstep proxy's events, and the state batches a plug-in that sees truth reads
        (network/attacker_sight.py)."""
        if event[0] == "state":
            self._sight.states(event[2])
        else:
            super()._dispatch(event, k)

    def _close_before(self, j: int) -> None:
        """Every open step before j closed, what was decided of them forwarded (a plug-in
        attacker failed at step j: the run stops there)."""
        for process, boxes in self._now.items():
            self._put_inboxes(process, InboxBatch(boxes[0].step, boxes, self._batch_sent,
                                                  self._batch_in, hold_ns=0))  # fmt: skip
        self._now = {}
        self._release(None)
        while self._open < j:
            self._close(self._open)

    # --- the run ----------------------------------------------------------------------------

    def _release(self, until: int | None) -> None:
        """Forward the held packets due by `until` (None: all of them)."""
        while self._held and (until is None or self._held[0][0] <= until):
            _, _, process, batch = heapq.heappop(self._held)
            self._put_inboxes(process, batch)

    def _close(self, k: int) -> None:
        decision = self._decision(k)
        self._decisions.pop(k - KEEP_STEPS, None)  # kept for a packet that comes late
        self._lat.pop(k - KEEP_STEPS, None)
        self._first.pop(k, None)
        self._open = k + 1
        packets = self._pending.pop(k, {})
        missing = sorted(self._everyone - packets.keys())
        for j in missing:
            self.missing_steps[j] += 1
        step = step_record(decision, self._given.pop(k, []), link=self.model.scope == "link",
                           missing=missing)  # fmt: skip
        self._out.put(self._pub_step, encode(step))
        self.stats.add(decision.attacked)

    def _due(self, k: int, now: int) -> bool:
        """Whether step k's record is due: every packet in, its time is up, or the agents
        are CLOSE_PERIODS steps further on."""
        if self._newest >= k + CLOSE_PERIODS:
            return True
        if self._t0 is not None and now >= self._t0 + self.timing.tick(k + 1) + self._close_ns:
            return True
        have = self._pending.get(k)
        if have is None:  # none came (every agent frozen): once a later step's time is up
            later = [s for s in self._first if s > k]
            return bool(later) and now >= self._first[min(later)] + self._close_ns
        return len(have) == len(self._everyone) or now >= self._first[k] + self._close_ns

    def _await_stragglers(self, T: int) -> None:
        """Every step closed: until each agent's packet of step T - 1 came, or TAIL_S passed.
        An agent's packets come in order, so then every earlier one of it came too: one still
        on its way when the last step closed (its sender held up) is forwarded, and judged late
        by its receiver, rather than lost without a fate at the run's end. An agent that
        missed the last step sends nothing: TAIL_S bounds the wait."""
        deadline = time.monotonic_ns() + round(TAIL_S * 1e9)
        while any(self._last_step.get(i, -1) < T - 1 for i in self._everyone):
            left = deadline - time.monotonic_ns()
            if left <= 0 or self.life.done():
                return
            try:
                event = self._events.get(timeout=left / 1e9)
            except queue.Empty:
                return
            self._dispatch(event, T)
            self._release(time.monotonic_ns())

    def _hold_to_the_end(self) -> None:
        """Every step closed: the held packets due before the run's end still go at their
        time (released early, a packet would arrive sooner than its hold says)."""
        if self._t0 is None:
            return
        end = self._t0 + self.timing.end_ns
        while self._held and self._held[0][0] <= end and not self.life.done():
            left = self._held[0][0] - time.monotonic_ns()
            if left > 0:
                self.life.stop.wait(left / 1e9)
            self._release(time.monotonic_ns())

    def run(self) -> bool:
        """Forward every step's packets as their fates are decided, close each step's record
        when it is due, then send the end word and the summary; True when all steps were
        done, False when stopped early."""
        gc.collect()
        gc.freeze()  # what set-up made is never collected: a step's collections stay short
        k, T = self.start_step, self.sc.run.steps
        while k < T:
            now = time.monotonic_ns()
            wake = [now + 200_000_000]
            if self._held:
                wake.append(self._held[0][0])
            if k in self._first:
                wake.append(self._first[k] + self._close_ns)
            if self._t0 is not None:
                wake.append(self._t0 + self.timing.tick(k + 1) + self._close_ns)
            try:
                event = self._events.get(timeout=max(0, min(wake) - now) / 1e9)
            except queue.Empty:
                if self.life.done():
                    return False
            else:
                self._dispatch(event, k)
            now = time.monotonic_ns()
            self._release(now)
            while k < T and self._due(k, now):
                self._close(k)
                k += 1
        self._await_stragglers(T)
        self._hold_to_the_end()
        self._release(None)  # past the run's end: their receivers record them as held
        for process in self._boxes:
            self._out.put(self._pub_inbox[process], encode(InboxBatch(T, [])))
        self._publish_summary()
        return True
