"""The attack proxy: the only path between agents, and the only place a packet is lost.

The wire carries one message per process and stream (testudo.model.messages' batches): the proxy
subscribes to every agent process's packet batches and checks each with
:class:`testudo.network.guard.PacketGuard` (garbage, wrong schema, an unknown process or
sender, a packet for an agent the process does not host, past or future step, duplicate):
a refused payload, or a refused packet in a batch, is counted and recorded on
names.rejected(run) with its code, key and step, and never reaches an agent; the batch's
other packets are taken. The process is the principal: the access control lets only the
process P put on names.packets(run, P), and `processes` (fixed by the launcher) says which
agents P hosts.

The attack of step k is drawn in step order, the live commands that arrived before it applied
first (names.attack_control, recorded on names.applied(run, "proxy") with the step):
:class:`testudo.agents.dos.AttackModel` gives the paper's alpha_i(k) (and the windows, periodic
attacks, link scope). A follower's inbox of step k is fixed as soon as the packets of step k
of all its in-neighbours are in: the ORIGINAL packets it received (re-encoded; floats
round-trip exactly through JSON), less the dropped ones: delivery is decided by
:func:`testudo.agents.delivery.inbox`, as in the simulator. Its content cannot change after
that, and an agent process's inbox batch of step k (one message: the inboxes of every
follower it hosts) goes out as soon as all of them are fixed, so a process need not wait for
the slowest agent of the step: the steps of a run pipeline, which is what makes a lockstep
run CPU-bound instead of latency-bound (see docs/performance.md). Step k is over when every
packet of it is in (or its senders are down, below): the inbox batches still owed go out,
then one proxy/step record. Without faults a run is deterministic whatever the machine load.

Faults: a sender whose liveliness token goes away (kill -9: GONE_GRACE_S later), or whose
packet of step k has not come `step_timeout` seconds after the proxy began collecting k (a
frozen process), is *down*: step k and the following ones are processed without it, its
receivers predict it by (7)-(8) (inbox "missing"), and after `lost_after` consecutive missing
steps they leave it out of (9) altogether (inbox "lost"). proxy/step lists the missing senders
and counts sent = dropped + delivered over the packets that came. A down sender is waited for
again from the first step it sends a valid packet for, or from the step being collected when
it sends one of a step done that is newer than the first it missed (a restarted agent catching
up: the packet is refused as "past", the wait for the next is bounded by `step_timeout`). At
the end the proxy publishes a summary: per receiver the nominal and effective attack rate (the
burst bound lowers alpha), the measured rate and the longest burst; the rejections per code;
the missing steps per sender.

A restarted proxy (`start_step` K) re-creates the attack model and fast-forwards it by deciding
steps 0..K-1 (one uniform per chain and step): exact unless live commands were applied before
the restart (those are not replayed).

The hub's death (network/reconnect.py) is not a fault of the agents: while the hub's token is
gone, vanished agent tokens are not deaths and no step times out; after its return the step
timeout starts again only once every agent not down has its token back (at most HOLD_S). The
inboxes and step records of the last steps are put again each time a token comes back, and a
copy of a packet the proxy has or no longer needs is ignored (no rejection).
"""

from __future__ import annotations

import queue
import time
from collections.abc import Sequence

import zenoh

from testudo.agents.delivery import Delivery, Links, Transit
from testudo.agents.dos import AttackDecision, AttackModel
from testudo.agents.plugin_attack import proxy_problem, restart_problem
from testudo.logformat import names
from testudo.model.errors import (
    ArgumentError,
    AttackerError,
    CommandError,
    MessageError,
    ScenarioError,
)
from testudo.model.messages import (
    Applied,
    AttackCommand,
    Inbox,
    InboxBatch,
    Packet,
    ProxySummary,
    Rejected,
    decode,
    encode,
)
from testudo.model.scenario import Scenario
from testudo.network.clock import LEAD
from testudo.network.guard import PacketGuard
from testudo.network.handoff import Handoff
from testudo.network.proxy_records import AttackStats, step_of
from testudo.network.proxy_records import inbox_record as inbox_record
from testudo.network.proxy_records import step_record as step_record
from testudo.network.reconnect import HubWatch, Resend, is_copy
from testudo.network.role import Lifetime, declare_alive
from testudo.network.session import reliable_publisher

STEP_TIMEOUT_S = 2.0
LOST_AFTER = 10  # consecutive missing steps before receivers drop a sender from (9)
FUTURE_STEPS = 2 * LEAD  # the clock allows at most done + LEAD; the rest is "future"
# A token's removal can overtake the owner's last packets (declarations travel at a higher
# priority): a sender whose token went is down only this long after.
GONE_GRACE_S = 0.25
HOLD_S = 30.0  # after the hub's return, the longest wait for the agents to reconnect


class Proxy:
    """The proxy of one run on an open session; `run()` returns after the last step."""

    REALTIME = False  # what plug-in attackers it can host (plugin_attack.proxy_problem)

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        sc: Scenario,
        life: Lifetime,
        *,
        step_timeout: float = STEP_TIMEOUT_S,
        lost_after: int = LOST_AFTER,
        start_step: int = 0,
        processes: Sequence[Sequence[int]] | None = None,
    ) -> None:
        """`processes`: the agents of each agent process (default: one process per agent)."""
        self.sc, self.run_id, self.life = sc, run_id, life
        self.step_timeout, self.lost_after = step_timeout, lost_after
        why = proxy_problem(sc, realtime=self.REALTIME) or restart_problem(sc, start_step)
        if why is not None:
            raise ScenarioError(why)
        self.model = AttackModel(sc)
        self.stats = AttackStats(self.model.followers)
        for k in range(start_step):  # fast-forward the random streams (see the module doc)
            self.stats.add(self.model.decide(k).attacked)
        self.start_step = start_step
        groups = [[i] for i in sc.agent_ids] if processes is None else processes
        self.processes = {names.process_name(g): tuple(sorted(g)) for g in groups}
        hosted = sorted(i for g in self.processes.values() for i in g)
        if hosted != list(sc.agent_ids):
            raise ArgumentError(f"processes {list(self.processes)}: host every agent once")
        self.guard = PacketGuard(sc, sc.dynamics.n, sc.dynamics.m, processes=self.processes)
        self.links = Links.of(sc)
        self.transit: Transit[Packet] = Transit(self.links)
        # Early inboxes need every packet that can arrive at a step to be in; with delay
        # models inboxes go out in step order instead (Transit's contract).
        # A plug-in that sees the packets decides step k once they are all in: no early inbox.
        plugins = self.model.plugins
        self._pipelined = not self.model.has_delay and not (plugins and plugins.sees_packets)
        self._senders = {r: [j for j, _ in sc.in_neighbours(r)] for r in self.model.followers}
        self._hears = {j: [r for r, ss in self._senders.items() if j in ss] for j in sc.agent_ids}
        self._decisions: dict[int, AttackDecision] = {}  # decided, step not finished yet
        self._next_decision = start_step
        self._failed: tuple[int, AttackerError] | None = None  # a plug-in's step and error
        # a process's followers (those with an inbox), and each follower's process
        self._boxes = {P: tuple(r for r in g if r in self._senders)
                       for P, g in self.processes.items()}  # fmt: skip
        self._boxes = {P: rs for P, rs in self._boxes.items() if rs}
        self._home = {r: P for P, rs in self._boxes.items() for r in rs}
        self._early: dict[int, dict[int, tuple[Delivery, Inbox]]] = {}  # step -> receiver ->
        self._left: dict[int, dict[str, int]] = {}  # step -> process -> its inboxes not fixed
        self._everyone = frozenset(sc.agent_ids)
        self._events: Handoff[tuple[str, str, bytes]] = Handoff()  # C hand-off
        self._pending: dict[int, dict[int, Packet]] = {}  # step -> sender -> packet
        self._commands: list[bytes] = []
        self.down: set[int] = set()  # senders not waited for
        self._gone_at: dict[int, float] = {}  # sender -> when its token went (not down yet)
        self._rejoin: dict[int, int] = {}  # down sender -> first step it sent again
        self._missing_run = dict.fromkeys(sc.agent_ids, 0)
        self.missing_steps = dict.fromkeys(sc.agent_ids, 0)
        self._pub_inbox = {
            P: reliable_publisher(session, names.inboxes(run_id, P)) for P in self._boxes
        }
        self._pub_step = reliable_publisher(session, names.proxy_step(run_id))
        self._pub_applied = reliable_publisher(session, names.applied(run_id, "proxy"))
        self._pub_summary = reliable_publisher(session, names.proxy_summary(run_id))
        self._pub_rejected = reliable_publisher(session, names.rejected(run_id))
        # the inboxes and step records of the steps that can be in flight (agents lead <= LEAD)
        self._out = Resend((len(self._boxes) + 1) * (FUTURE_STEPS + 2))
        self.hub = HubWatch(session, run_id, lambda: self._events.put(("hub", "", b"")))
        self._settled: float | None = None  # the hub return after which all agents were back
        self._subs = [
            session.declare_subscriber(names.packets(run_id, "*"), self._on_packet),
            session.declare_subscriber(names.attack_control(run_id), self._on_command),
            session.liveliness().declare_subscriber(
                names.alive(run_id, "agent/*"), self._on_alive, history=True
            ),
        ]
        self._token = declare_alive(session, run_id, "proxy")

    def _on_packet(self, sample: zenoh.Sample) -> None:
        kind = "copy" if is_copy(sample) else "packet"
        self._events.put((kind, str(sample.key_expr), sample.payload.to_bytes()))

    def _on_command(self, sample: zenoh.Sample) -> None:
        self._events.put(("command", "", sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._events.put(("gone", str(sample.key_expr), b""))

    def _dispatch(self, event: tuple, k: int) -> None:
        """One event of the queue, step k open: (kind, key, payload[, the time it came in, ns]).

        A "command" waits for its step, a "gone" agent's token starts its grace (_settle_gone),
        the "hub" back re-sends what is in flight, a "packet" or "copy" batch is taken (_take).
        """
        kind, key, payload, *at = event
        if kind == "command":
            self._commands.append(payload)
        elif kind == "gone":
            self._gone(key)
        elif kind == "hub":
            if self.hub.resend_due():
                self._out.again()
        else:
            self._take(key, payload, k, copy=kind == "copy", at_ns=at[0] if at else None)

    def _take(
        self, key: str, payload: bytes, k: int, *, copy: bool = False, at_ns: int | None = None
    ) -> None:
        """One packet batch: each packet the guard accepts is taken, each refused one recorded.
        A copy (put again) is passed over for the packets the proxy holds or no longer needs:
        not a rejection. `at_ns`, when the batch came in, is real time's (proxy_realtime)."""

        def needless(p: Packet) -> bool:
            return p.step < k or self._pending.get(p.step, {}).get(p.sender) == p

        for v in self.guard.check_batch(
            payload, key, k, k + FUTURE_STEPS, needless=needless if copy else None
        ):
            if v.ok:
                assert v.packet is not None
                self._accept(v.packet)
                continue
            assert v.rejection is not None
            rej = Rejected(k, v.rejection.code, key, v.rejection.text)
            self._pub_rejected.put(encode(rej))
            if v.packet is not None:  # "past": the guard gives the packet with it
                self._late(v.packet, k)

    def _accept(self, p: Packet) -> None:
        packets = self._pending.setdefault(p.step, {})
        packets[p.sender] = p
        if p.sender in self.down:
            self._rejoin[p.sender] = min(self._rejoin.get(p.sender, p.step), p.step)
        # A receiver all of whose senders are in has its inbox fixed now, before the step is
        # over (its content cannot change: the step's decision is fixed, packets only come);
        # its process's batch goes out once every follower in it is fixed.
        if not self._pipelined:
            return
        early = self._early.setdefault(p.step, {})
        for r in self._hears[p.sender]:
            if r not in early and all(j in packets for j in self._senders[r]):
                if self._failed is not None and self._failed[0] <= p.step:
                    return  # the step cannot be decided: it is never finished
                try:
                    decision = self._decision(p.step)
                except AttackerError:
                    return  # raised again when the step is to be finished
                early[r] = self._inbox(p.step, r, packets, decision, False)
                P = self._home[r]
                left = self._left.setdefault(p.step, {})
                left[P] = left.get(P, len(self._boxes[P])) - 1
                if left[P] == 0:
                    self._send(p.step, P, [early[q][1] for q in self._boxes[P]])

    def _late(self, p: Packet, k: int) -> None:
        """A down sender's packet of a step done, newer than the first step it missed: it is
        alive and catching up (a restarted agent runs the inboxes it got while down), so it is
        awaited again from step k. A dead sender's last packets, come late, are no newer."""
        j = p.sender
        if j in self.down and p.step > k - self._missing_run[j]:
            self._rejoin.setdefault(j, k)

    def _gone(self, key: str) -> None:
        role = key.rsplit("/", 1)[-1]
        if role.isdecimal() and int(role) in self._everyone:
            self._gone_at.setdefault(int(role), time.monotonic())

    def _settle_gone(self) -> float:
        """Senders gone GONE_GRACE_S ago are down; returns the seconds to the next such."""
        if not self._gone_at and self.hub.lost_at is None:
            return 0.2  # nobody going, the hub never lost (per event: keep it cheap)
        now, wait = time.monotonic(), 0.2
        if self._holding():
            self._gone_at.clear()  # the tokens went with the hub's: nobody died
            return wait
        for j, t in list(self._gone_at.items()):
            if now - t >= GONE_GRACE_S:
                del self._gone_at[j]
                self.down.add(j)
                self._rejoin.pop(j, None)
            else:
                wait = min(wait, t + GONE_GRACE_S - now)
        return wait

    def _apply_commands(self, k: int) -> None:
        for raw in self._commands:
            try:
                msg = Applied(k, self.model.apply(decode(raw, AttackCommand)))
            except (MessageError, CommandError) as exc:
                msg = Applied(k, error=str(exc), raw=raw.decode(errors="replace"))
            self._pub_applied.put(encode(msg))
        self._commands.clear()

    def _awaited(self, k: int) -> bool:
        """Whether some sender's packet of step k is still awaited."""
        have = self._pending.get(k, {})
        # fewer packets than senders up: one of those is awaited (down is a subset of
        # everyone). Checked per packet, so no pass over all senders before the last ones
        # (N = 1000: that pass was a third of the proxy's time).
        if len(have) < len(self._everyone) - len(self.down):
            return True
        return any(
            j not in have and (j not in self.down or self._rejoin.get(j, k + 1) <= k)
            for j in self._everyone
        )

    def _decision(self, k: int, packets: dict[int, Packet] | None = None) -> AttackDecision:
        """The attack at step k, drawn in step order (whatever is missing: streams stay aligned),
        the live commands that came before applied first; `packets`: step k's, all that came
        (what a plug-in attacker that sees packets is shown). A plug-in attacker that fails at
        step j raises its AttackerError once step j is to be finished, so that every step
        before it goes out whole."""
        while self._next_decision <= k and self._failed is None:
            j = self._next_decision
            self._apply_commands(j)
            seen = packets if j == k and self.model.plugins is not None else None
            try:
                self._decisions[j] = (
                    self.model.decide(j) if seen is None else self.model.decide(j, seen)
                )
            except AttackerError as exc:
                self._failed = (j, exc)
                break
            self._next_decision += 1
        if self._failed is not None and self._failed[0] <= k:
            raise self._failed[1]
        return self._decisions[k]

    def _inbox(
        self, k: int, r: int, packets: dict[int, Packet], decision: AttackDecision, missing: bool
    ) -> tuple[Delivery, Inbox]:
        """Receiver r's delivery of step k and its inbox message.

        `missing`: some sender of the step is missing (the inbox then says which of r's are)."""
        d = self.transit.inbox(r, packets, decision, step_of)
        gone = list(d.missing) if missing else []
        lost = [j for j in gone if self._missing_run[j] > self.lost_after]
        return d, inbox_record(k, d, gone, lost)

    def _send(self, k: int, process: str, inboxes: list[Inbox]) -> None:
        """Publish one process's inbox batch of step k."""
        self._out.put(self._pub_inbox[process], encode(InboxBatch(k, inboxes)))

    def _deliver(self, k: int, packets: dict[int, Packet]) -> None:
        """Finish step k: the inbox batches not sent yet, then the proxy/step record."""
        decision = self._decision(k, packets)
        del self._decisions[k]
        early = self._early.pop(k, {})
        left = self._left.pop(k, {})
        missing = sorted(self._everyone - packets.keys())
        for j in self._everyone:
            if j in packets:
                self._missing_run[j] = 0
                self.down.discard(j)
                self._rejoin.pop(j, None)
            else:
                self._missing_run[j] += 1
                self.missing_steps[j] += 1
                self.down.add(j)
                if self._rejoin.get(j, k + 1) <= k:
                    del self._rejoin[j]  # awaited and not come: it must send again
        boxes: list[Delivery] = []
        for P, rs in self._boxes.items():
            got = [
                early[r] if r in early else self._inbox(k, r, packets, decision, bool(missing))
                for r in rs
            ]
            if left.get(P) != 0:  # not sent early
                self._send(k, P, [b for _, b in got])
            boxes += [d for d, _ in got]
        step = step_record(
            decision,
            boxes,
            link=self.model.scope == "link",
            missing=missing,
            in_flight=self.transit.in_flight,
        )
        self._out.put(self._pub_step, encode(step))
        self.stats.add(decision.attacked)

    def run(self) -> bool:
        """Process every step; True when all were done, False when stopped early."""
        k = self.start_step
        began: float | None = None  # when the first packet of step k came (the timeout's start)
        while k < self.sc.run.steps:
            wait = self._settle_gone()
            if began is not None:
                wait = min(wait, began + self.step_timeout - time.monotonic())
            try:
                event = self._events.get(timeout=max(0.0, min(0.2, wait)))
            except queue.Empty:
                if self.life.done():
                    return False
            else:
                self._dispatch(event, k)
            self._settle_gone()
            if self._holding():
                began = None  # the step timeout starts once the agents have reconnected
            while k < self.sc.run.steps:
                if k not in self._pending:
                    # No packet of step k yet: nothing to step on. When every agent is gone
                    # (a shutdown), stepping on would fake the rest of the run, all "missing".
                    break
                if began is None and not self._holding():
                    began = time.monotonic()
                if self._awaited(k) and (
                    began is None or time.monotonic() - began < self.step_timeout
                ):
                    break  # a packet is awaited and the step has not timed out
                # all in, or the step timed out: the awaited ones are down from now on
                self._deliver(k, self._pending.pop(k, {}))
                k, began = k + 1, None
        self._publish_summary()
        return True

    def _publish_summary(self) -> None:
        """The run's totals (names.proxy_summary), once its last step is out."""
        summary = ProxySummary(
            steps=self.stats.steps,
            max_burst=self.sc.attack.max_burst,
            receivers=self.stats.receivers(self.sc),
            rejected=dict(self.guard.counts),
            missing_steps={str(j): n for j, n in self.missing_steps.items() if n},
            start_step=self.start_step,
        )
        self._pub_summary.put(encode(summary))

    def _holding(self) -> bool:
        """True while the hub is gone, and after its return until every agent not down is
        back (at most HOLD_S): no step times out meanwhile."""
        hub = self.hub
        if hub.lost_at is None or (hub.back_at is not None and hub.back_at == self._settled):
            return False  # no loss, or this return settled already (per event: keep it cheap)
        if hub.down:
            return True
        assert hub.back_at is not None
        if time.monotonic() - hub.back_at <= HOLD_S and any(
            f"agent/{j}" not in hub.up for j in self._everyone - self.down
        ):
            return True
        self._settled = hub.back_at
        return False

    def close(self) -> None:
        """Undeclare the proxy's hub watch, liveliness token and subscribers."""
        self.hub.undeclare()
        self._token.undeclare()
        for s in self._subs:
            s.undeclare()
