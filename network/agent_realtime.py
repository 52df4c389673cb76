"""An agent process in real time: its ticks on its own clock, fates judged as packets come.

The steps of testudo.agents.realtime's in-process loop, on the wall clock (docs/realtime.md):

- tick k is at t0 + k P on this process's time.monotonic_ns(), t0 from the clock's word
  (testudo.agents.timing.start_on_my_clock): an absolute schedule, no drift;
- at tick k every hosted agent senses and the process puts its packets at once, as ONE
  PacketBatch with the time it put them (`sent_ns`, ns since its tick 0);
- the proxy forwards each packet as soon as it decided its fate (network/proxy_realtime.py):
  an inbox batch that comes is stamped on receipt and handed to the follower's
  :class:`testudo.agents.timing.ReceiverTiming`, the receiver's half of the model;
- follower i computes u(k) (9) at c_k = min(its deadline, the arrival of the last of its
  in-neighbours' packets of step k) (ReceiverTiming.compute_ns), from the inbox that
  ReceiverTiming.close gives at that moment; then every plant advances;
- a step whose next tick has passed before the process came to it is *missed*: a frozen
  process (SIGSTOP, an [[attack.stall]], a live Stall) catches up to the current tick, each
  missed step by AgentCore.miss (plant on with the input held, filter predicts).

Each fate keeps the packet's stamps on the way (the proxy's receipt and put, the attack's
hold: testudo.agents.timing.Hops), and each AgentStep the CPU time the whole process used
since its previous step ended (time.process_time_ns: every thread, Zenoh's included).

Every packet's fate goes out as one PacketFate per put on names.packet_fate(run, receiver),
every step of every agent as one AgentStep per put on names.agent_step(run, agent) (clock
"monotonic"). The AgentSteps of the last step go out last, after the fates that the proxy's end
word (an InboxBatch of step T) settles: the recorder counts them among the run's last
messages. A stall freezes the whole process (all the agents it hosts).
"""

from __future__ import annotations

import gc
import time

import msgspec

from testudo.agents.timing import Hops, ReceiverTiming, Timing, start_on_my_clock
from testudo.logformat import names
from testudo.model.errors import MessageError
from testudo.model.messages import (
    AgentStep,
    Applied,
    AttackCommand,
    InboxBatch,
    Packet,
    PacketBatch,
    PacketFate,
    Stall,
    State,
    StateBatch,
    decode,
    encode,
)
from testudo.network.clock import boot_id
from testudo.network.session import express_publisher, reliable_publisher

END_WAIT_S = 5.0  # after the last step, the longest wait for the proxy's end word
CLOCK = "monotonic"


class RealtimeAgents:
    """The real-time steps of an agent host (testudo.network.agent_host.AgentHost)."""

    def __init__(self, host) -> None:
        sc, tick = host.sc, host.tick
        self.host, self.cores = host, host.cores
        self.timing = Timing.with_period(sc, tick.period_ns)
        self.t0 = start_on_my_clock(tick.start_ns, tick.sent_ns or tick.start_ns, host.tick_at,
                                    same_host=tick.boot == boot_id() != "")  # fmt: skip
        self.rt = {c.id: ReceiverTiming(c.id, [s for s, _ in c.neighbours], self.timing, CLOCK)
                   for c in self.cores if c.neighbours}  # fmt: skip
        n, m = sc.dynamics.n, sc.dynamics.m
        self._fits = lambda p: len(p.x_hat) == n and len(p.u_prev) == m
        self.content: dict[tuple[int, int, int], Packet] = {}  # (receiver, sender, step)
        self.closed_at = dict.fromkeys(self.rt, -1)
        self.ended = not self.rt  # the proxy's end word came (a leader alone waits for none)
        mine = {c.id for c in self.cores}
        self.stalls = {s.step: s.ms for s in sc.attack.stall if s.agent in mine}
        self.live: list[float] = []  # live Stall commands' ms, not applied yet
        self.step = 0
        s, rid = host.session, host.run_id
        self.pub_fate = {i: reliable_publisher(s, names.packet_fate(rid, i)) for i in self.rt}
        self.pub_step = {i: reliable_publisher(s, names.agent_step(rid, i)) for i in mine}
        self.pub_applied = {i: reliable_publisher(s, names.applied(rid, f"agent/{i}"))
                            for i in mine}  # fmt: skip
        self.pub_packets = express_publisher(s, names.packets(rid, host.process))
        self.pub_states = reliable_publisher(s, names.states(rid, host.process))
        self.last: list[AgentStep] = []  # the last step's records: put at the very end
        self._cpu = time.process_time_ns()  # the process's CPU time when its last step ended
        host.on_inbox, host.on_command = self.on_inbox, self.on_command
        _warm_up()
        gc.collect()
        gc.freeze()  # what set-up made is never collected: a step's collections stay short

    def now(self) -> int:
        """The time on this process's clock, ns since tick 0."""
        return time.monotonic_ns() - self.t0

    # --- what comes --------------------------------------------------------------------------

    def on_inbox(self, batch: InboxBatch, at_ns: int) -> None:
        """Hand an inbox batch's packets and drops to the receivers' ReceiverTiming.

        Args:
            batch: the proxy's inbox batch (of step T: the proxy's end word).
            at_ns: when it came, on time.monotonic_ns().
        """
        if batch.step >= self.timing.steps:
            self.ended = True  # the proxy's end word: everything it forwarded came before it
            return
        at = at_ns - self.t0
        sent = batch.sent_ns if batch.sent_ns is not None else self.timing.tick(batch.step)
        hops = Hops(batch.proxy_in_ns, batch.proxy_out_ns, batch.hold_ns)
        for box in batch.inboxes:
            rt = self.rt.get(box.receiver)
            if rt is None:
                continue
            # one the loop had no chance to see before it closed a step arrives after it
            arrival = max(at, self.closed_at[box.receiver] + 1)
            for p in box.packets:
                if self._fits(p):
                    rt.arrive(p.sender, p.step, sent, arrival, hops)
                    self.content[(box.receiver, p.sender, p.step)] = p
            for s in box.dropped:
                self._fates([rt.dropped(s, box.step, sent)])

    def on_command(self, payload: bytes) -> None:
        """Take a live Stall for a hosted agent (applied at the next tick) and record it on
        names.applied, or its error when `ms` is negative; other commands are the proxy's."""
        try:
            cmd = decode(payload, AttackCommand)
        except MessageError:
            return  # the proxy records what it cannot read
        if isinstance(cmd, Stall) and cmd.agent in self.pub_step:
            if cmd.ms >= 0:
                self.live.append(cmd.ms)
                msg = Applied(self.step, cmd)
            else:
                msg = Applied(self.step, error=f"ms: {cmd.ms!r} is negative",
                              raw=payload.decode(errors="replace"))  # fmt: skip
            self.pub_applied[cmd.agent].put(encode(msg))

    # --- the steps ---------------------------------------------------------------------------

    def run(self) -> bool:
        """Every step at its tick (missed while frozen), then the last fates and steps; True
        when all steps were done, False when stopped early."""
        tm, k = self.timing, 0
        while k < tm.steps:
            self.step = k
            if not self._wait_until(tm.tick(k)):
                return False
            freeze = self.live.pop(0) if self.live else self.stalls.pop(k, None)
            if freeze is not None:  # frozen from now (a file's stall: from tick k) for ms
                t = max(self.now(), tm.tick(k)) + round(freeze * 1e6)
                while self.now() < t and not self.host.life.stop.wait((t - self.now()) / 1e9):
                    pass
                continue  # the same k, now most likely past: missed
            if self.now() >= tm.tick(k + 1):
                self._miss(k)
            elif not self._run_step(k):
                return False
            k += 1
        return self._finish()

    def _wait_until(self, t: int) -> bool:
        while (left := t - self.now()) > 0:
            if not self.host.pump(min(left / 1e9, 0.2)):
                return False
        return not self.host.life.done()

    def _drain(self) -> None:
        while self.host.pending():
            self.host.pump(0)

    def _run_step(self, k: int) -> bool:
        tm = self.timing
        t = tm.tick(k)
        batch = PacketBatch(k, [c.sense() for c in self.cores], self.now())
        self.pub_packets.put(encode(batch))
        records: dict[int, State] = {}
        steps: list[AgentStep] = []
        for c in self.cores:
            if c.id not in self.rt:  # the leader: nothing to wait for
                begin = self.now()
                records[c.id] = c.act()
                end = self.now()
                steps.append(AgentStep(k, c.id, t, CLOCK, begin, end, False, end > tm.tick(k + 1)))
        todo = set(self.rt)
        while todo:
            self._drain()
            now = self.now()
            due = {r: self.rt[r].compute_ns(k) for r in todo}
            ready = sorted(r for r in todo if due[r] <= now)
            if not ready:
                if not self.host.pump(min((min(due.values()) - now) / 1e9, 0.2)):
                    return False
                continue
            for r in ready:
                at = self.now()
                got, fates = self.rt[r].close(k, at)
                self.closed_at[r] = at
                core = next(c for c in self.cores if c.id == r)
                records[r] = core.act([self.content.pop((r, s, j)) for s, j in sorted(got)])
                end = self.now()
                self._drop_unused(fates)
                self._fates(fates)
                steps.append(AgentStep(k, r, t, CLOCK, at, end, False, end > tm.tick(k + 1)))
                todo.discard(r)
        self._end_step(k, records, steps)
        return True

    def _miss(self, k: int) -> None:
        """Step k came and went while the process was frozen (AgentCore.miss)."""
        t, now = self.timing.tick(k), self.now()
        records = {c.id: c.miss() for c in self.cores}
        self._drain()
        for r, rt in self.rt.items():
            _, fates = rt.close(k, now, running=False)
            self.closed_at[r] = now
            self._drop_unused(fates)
            self._fates(fates)
        steps = [AgentStep(k, c.id, t, CLOCK, missed=True, overrun=True) for c in self.cores]
        self._end_step(k, records, steps)

    def _end_step(self, k: int, records: dict[int, State], steps: list[AgentStep]) -> None:
        for c in self.cores:
            c.advance()
        self.pub_states.put(encode(StateBatch(k, [records[c.id] for c in self.cores])))
        cpu, self._cpu = time.process_time_ns() - self._cpu, time.process_time_ns()
        steps = [msgspec.structs.replace(a, cpu_ns=cpu) for a in steps]
        if k == self.timing.steps - 1:
            self.last = steps
        else:
            for a in steps:
                self.pub_step[a.agent].put(encode(a))

    def _finish(self) -> bool:
        """After the last step: the fates still open once the proxy's end word came."""
        deadline = time.monotonic() + END_WAIT_S
        while not self.ended and time.monotonic() < deadline:
            if not self.host.pump(0.1):
                break
        self._drain()
        for rt in self.rt.values():
            left = rt.finish()
            self._drop_unused(left)
            self._fates(left)
        for a in self.last:
            self.pub_step[a.agent].put(encode(a))
        return True

    def _drop_unused(self, fates) -> None:
        for f in fates:
            if f.used is None:
                self.content.pop((f.receiver, f.sender, f.step), None)

    def _fates(self, fates: tuple[PacketFate, ...] | list[PacketFate]) -> None:
        for f in fates:
            self.pub_fate[f.receiver].put(encode(f))


def run_realtime(host) -> bool:
    """Run every step of `host` in real time; True when done, False when stopped early."""
    return RealtimeAgents(host).run()


def _warm_up() -> None:
    """Encode and decode each real-time message once before tick 0: msgspec builds a type's
    codec on first use, which made step 0 late by several ms in every record."""
    p = Packet(0, 0, [0.0], [0.0])
    for msg in (PacketBatch(0, [p], 0), StateBatch(0, []), AgentStep(0, 0, 0, CLOCK),
                PacketFate(0, 0, 1, "on_time", 0, 0, CLOCK)):  # fmt: skip
        decode(encode(msg), type(msg))
    decode(encode(InboxBatch(0, [], 0)), InboxBatch)
