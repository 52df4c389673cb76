"""The step clock: publishes on names.clock_tick {"step": K}, the highest step agents may run.

Step 0 is allowed only once every expected role is alive (liveliness), so no early message
is lost. Lockstep itself comes from the data (an agent's step k needs its inbox of step k);
the clock only caps how far ahead of the slowest agent anyone may run:

- unpaced: K = done + LEAD, where done is the last step the proxy reported (proxy/step). The
  lead is the pipeline's depth: each process wakes up for several steps' messages at once
  (fewer, warmer wake-ups). A deeper lead runs faster, with diminishing returns (the figures:
  docs/performance.md); 32 keeps a pause, or a live command, within 32 steps;
- `pace` HZ: K grows by one every 1/HZ seconds, never beyond done + 1.

Commands on names.clock_control (testudo.model.messages.ClockCommand): Pause, Resume,
StepOnce (one more step while paused), Pace (0 Hz = unpaced). Each is published on
names.applied(run, "clock") as an Applied record with the permission K at that moment (or an
error). Unpaced, a tick goes out every LEAD/2 steps (fewer messages); it is re-sent every
second, so a late joiner catches up, and at once when a token comes back after the hub's death
(network/reconnect.py).

Real time (:func:`run_realtime_clock`, docs/realtime.md): once every role is alive the clock
fixes tick 0 at START_S from now on its time.monotonic_ns() and allows every step at once;
its ticks carry that start, the period and the host's boot id, so each agent process keeps
its own ticks on its own clock (testudo.agents.timing.start_on_my_clock). It re-sends that
word every RESEND_S for late joiners and refuses the pace commands (the period is fixed).
"""

from __future__ import annotations

import contextlib
import queue
import time
from pathlib import Path

import zenoh

from testudo.logformat import names
from testudo.model.errors import CommandError, MessageError
from testudo.model.messages import (
    Applied,
    ClockCommand,
    Pace,
    Pause,
    ProxyStep,
    Resume,
    StepOnce,
    Tick,
    decode,
    encode,
)
from testudo.network.handoff import Handoff
from testudo.network.reconnect import HubWatch, Resend
from testudo.network.role import AliveWatch, Lifetime, declare_alive
from testudo.network.session import reliable_publisher

LEAD = 32  # see above
RESEND_S = 1.0
START_S = 0.5  # real time: tick 0 this long after every role is alive (the word must reach all)
_BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str:
    """This host's boot id: processes that share it share time.monotonic_ns()."""
    try:
        return _BOOT_ID.read_text().strip()
    except OSError:
        return ""  # unknown: every agent then counts from its own receipt of the tick


class ClockState:
    """The permission logic, transport-free (unit-tested on its own)."""

    def __init__(self, steps: int, *, hz: float = 0.0) -> None:
        if hz < 0:
            raise ValueError(f"pace: {hz!r} Hz is negative")
        self.steps, self.hz = steps, hz
        self.done = -1  # last step the proxy finished
        self.allowed = -1
        self.paused = False
        self._next_tick = 0.0

    def progress(self, step: int) -> None:
        self.done = max(self.done, step)

    def command(self, cmd: ClockCommand) -> ClockCommand:
        """Apply one command; returns it as applied. Raises CommandError for a bad one."""
        if isinstance(cmd, Pause):
            self.paused = True
        elif isinstance(cmd, Resume):
            self.paused = False
        elif isinstance(cmd, StepOnce):
            if not self.paused:
                raise CommandError("step: only while paused")
            self.allowed = min(self.allowed + 1, self.steps - 1)
        elif isinstance(cmd, Pace):
            if not cmd.hz >= 0:
                raise CommandError(f"hz: {cmd.hz!r} is not a number >= 0")
            self.hz = float(cmd.hz)
        else:
            raise CommandError(f"{cmd!r} is not a clock command")
        return cmd

    def update(self, now: float) -> int:
        """The permission at time `now` (monotonic seconds)."""
        if not self.paused:
            if self.hz == 0:
                self.allowed = max(self.allowed, self.done + LEAD)
            elif now >= self._next_tick and self.allowed <= self.done:
                self.allowed += 1
                self._next_tick = now + 1.0 / self.hz
        self.allowed = min(self.allowed, self.steps - 1)
        return self.allowed

    def wake_in(self, now: float) -> float:
        if self.hz > 0 and not self.paused:
            return max(0.0, min(self._next_tick - now, RESEND_S))
        return RESEND_S

    @property
    def finished(self) -> bool:
        return self.done >= self.steps - 1


def _wire(session: zenoh.Session, run_id: str, events: Handoff[tuple[str, bytes]]):
    """The clock's keys: its tick and applied publishers, and the proxy's steps and the clock
    commands handed to `events` as ("step" | "cmd", payload)."""
    pub_tick = reliable_publisher(session, names.clock_tick(run_id))
    pub_applied = reliable_publisher(session, names.applied(run_id, "clock"))
    subs = [
        session.declare_subscriber(
            names.proxy_step(run_id), lambda s: events.put(("step", s.payload.to_bytes()))
        ),
        session.declare_subscriber(
            names.clock_control(run_id), lambda s: events.put(("cmd", s.payload.to_bytes()))
        ),
    ]
    return pub_tick, pub_applied, subs


def run_clock(
    session: zenoh.Session,
    run_id: str,
    steps: int,
    expected: set[str],
    life: Lifetime,
    *,
    hz: float = 0.0,
    done: int = -1,
) -> bool:
    """Drive one run; True when the proxy reported the last step, False when stopped.

    `done`: the last step the proxy finished before this clock started (a restarted clock).
    """
    state = ClockState(steps, hz=hz)
    state.progress(done)
    state.allowed = max(state.allowed, done)  # paced: continue from there, not from step 0
    events: Handoff[tuple[str, bytes]] = Handoff()  # C hand-off
    pub_tick, pub_applied, subs = _wire(session, run_id, events)
    token = declare_alive(session, run_id, "clock")
    watch = AliveWatch(session, run_id)
    hub = HubWatch(session, run_id, lambda: events.put(("hub", b"")))
    out = Resend(1)  # the last tick
    try:
        while watch.wait(expected, 1.0, life):  # no deadline: a hand-started agent may be slow
            if life.done():
                return False
        last_sent, sent_at, urgent = -1, 0.0, True
        while not state.finished:
            now = time.monotonic()
            k = state.update(now)
            # unpaced, the agents are >= LEAD/2 steps from a stall: one tick per LEAD/2 steps
            batch = 1 if state.hz > 0 or k == steps - 1 else LEAD // 2
            if (k != last_sent and (urgent or k - last_sent >= batch)) or (
                now - sent_at >= RESEND_S
            ):
                out.put(pub_tick, encode(Tick(k, state.hz)))
                last_sent, sent_at, urgent = k, now, False
            try:
                kind, payload = events.get(timeout=state.wake_in(now))
            except queue.Empty:
                if life.done():
                    return False
                continue
            if kind == "step":
                with contextlib.suppress(MessageError):  # only the proxy publishes here (ACL)
                    state.progress(decode(payload, ProxyStep).step)
                continue
            if kind == "hub":
                if hub.resend_due():
                    out.again()
                continue
            try:
                cmd = state.command(decode(payload, ClockCommand))
                urgent = True
                msg = Applied(state.update(time.monotonic()), cmd)
            except (MessageError, CommandError) as exc:
                msg = Applied(state.allowed, error=str(exc), raw=payload.decode(errors="replace"))
            pub_applied.put(encode(msg))
        return True
    finally:
        hub.undeclare()
        watch.undeclare()
        token.undeclare()
        for s in subs:
            s.undeclare()


def run_realtime_clock(
    session: zenoh.Session,
    run_id: str,
    steps: int,
    period_ns: int,
    expected: set[str],
    life: Lifetime,
) -> bool:
    """Real time: tick 0 fixed once every expected role is alive, every step allowed; True
    when the proxy reported the last step, False when stopped."""
    events: Handoff[tuple[str, bytes]] = Handoff()  # C hand-off
    pub_tick, pub_applied, subs = _wire(session, run_id, events)
    token = declare_alive(session, run_id, "clock")
    watch = AliveWatch(session, run_id)
    boot = boot_id()
    try:
        while watch.wait(expected, 1.0, life):
            if life.done():
                return False
        start = time.monotonic_ns() + round(START_S * 1e9)
        done, sent_at = -1, -1.0
        while done < steps - 1:
            now = time.monotonic()
            if now - sent_at >= RESEND_S:
                tick = Tick(steps - 1, 0.0, start, period_ns, time.monotonic_ns(), boot)
                pub_tick.put(encode(tick))
                sent_at = now
            try:
                kind, payload = events.get(timeout=RESEND_S)
            except queue.Empty:
                if life.done():
                    return False
                continue
            if kind == "step":
                with contextlib.suppress(MessageError):  # only the proxy publishes here (ACL)
                    done = max(done, decode(payload, ProxyStep).step)
            else:
                msg = Applied(steps - 1, error="real time: the period is fixed (--speed)",
                              raw=payload.decode(errors="replace"))  # fmt: skip
                pub_applied.put(encode(msg))
        return True
    finally:
        watch.undeclare()
        token.undeclare()
        for s in subs:
            s.undeclare()
