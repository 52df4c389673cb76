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
import dataclasses
import queue
import time
from collections.abc import Iterator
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
FIXED_PERIOD = "real time: the period is fixed (--speed)"  # a pace command's answer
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
        """Note that the proxy finished step `step`.

        Args:
            step: the step the proxy reported (proxy/step).
        """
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
        """Seconds until the clock must wake up next (the next paced tick, or a re-send).

        Args:
            now: the time, in monotonic seconds.
        """
        if self.hz > 0 and not self.paused:
            return max(0.0, min(self._next_tick - now, RESEND_S))
        return RESEND_S

    @property
    def finished(self) -> bool:
        """Whether the proxy has finished the run's last step."""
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


class _RunStoppedError(Exception):
    """The run was stopped (its Lifetime is done) while the clock waited."""


@dataclasses.dataclass
class _Wiring:
    """The clock's keys (_wire), with the queue their callbacks fill.

    Args:
        events: ("step" | "cmd" | "hub", payload), from Zenoh's callbacks.
        pub_tick: the tick's publisher (names.clock_tick).
        pub_applied: the applied commands' publisher (names.applied(run, "clock")).
        hub: the watch of the hub's death (lockstep only: real time re-sends on its own).
    """

    events: Handoff[tuple[str, bytes]]
    pub_tick: zenoh.Publisher
    pub_applied: zenoh.Publisher
    hub: HubWatch | None

    def next_event(self, timeout: float, life: Lifetime) -> tuple[str, bytes] | None:
        """The next event, or None after `timeout` seconds; raises _RunStoppedError once `life` is
        done."""
        try:
            return self.events.get(timeout=timeout)
        except queue.Empty:
            if life.done():
                raise _RunStoppedError from None
            return None


def _proxy_step(payload: bytes) -> int:
    """The step a proxy/step record says the proxy finished; -1 for a malformed one (only the
    proxy publishes there: the ACL)."""
    try:
        return decode(payload, ProxyStep).step
    except MessageError:
        return -1


def _refusal(allowed: int, error: str, payload: bytes) -> Applied:
    """The applied record of a clock command refused with `error`, `allowed` steps allowed."""
    return Applied(allowed, error=error, raw=payload.decode(errors="replace"))


@contextlib.contextmanager
def _clock_of_run(
    session: zenoh.Session, run_id: str, expected: set[str], life: Lifetime, *, hub: bool
) -> Iterator[_Wiring]:
    """The clock's keys and liveliness token, once every expected role is alive (no deadline:
    a hand-started agent may be slow); raises _RunStoppedError if the run stops first. Everything is
    undeclared on the way out."""
    events: Handoff[tuple[str, bytes]] = Handoff()  # C hand-off
    pub_tick, pub_applied, subs = _wire(session, run_id, events)
    token = declare_alive(session, run_id, "clock")
    watch = AliveWatch(session, run_id)
    hub_watch = HubWatch(session, run_id, lambda: events.put(("hub", b""))) if hub else None
    try:
        while watch.wait(expected, 1.0, life):
            if life.done():
                raise _RunStoppedError
        yield _Wiring(events, pub_tick, pub_applied, hub_watch)
    finally:
        if hub_watch is not None:
            hub_watch.undeclare()
        watch.undeclare()
        token.undeclare()
        for s in subs:
            s.undeclare()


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
    """Drive one lockstep run.

    Args:
        session: the clock's Zenoh session.
        run_id: the run's id (names.name).
        steps: the run's steps.
        expected: the roles that must be alive before step 0 is allowed.
        life: the role's lifetime (stopped from outside).
        hz: the pace in steps a second (0: unpaced).
        done: the last step the proxy finished before this clock started (a restarted clock).

    Returns:
        True when the proxy reported the last step, False when stopped.
    """
    state = ClockState(steps, hz=hz)
    state.progress(done)
    state.allowed = max(state.allowed, done)  # paced: continue from there, not from step 0
    out = Resend(1)  # the last tick
    try:
        with _clock_of_run(session, run_id, expected, life, hub=True) as w:
            last_sent, sent_at, urgent = -1, 0.0, True
            while not state.finished:
                now = time.monotonic()
                k = state.update(now)
                # unpaced, the agents are >= LEAD/2 steps from a stall: one tick per LEAD/2 steps
                batch = 1 if state.hz > 0 or k == steps - 1 else LEAD // 2
                if (k != last_sent and (urgent or k - last_sent >= batch)) or (
                    now - sent_at >= RESEND_S
                ):
                    out.put(w.pub_tick, encode(Tick(k, state.hz)))
                    last_sent, sent_at, urgent = k, now, False
                got = w.next_event(state.wake_in(now), life)
                if got is None:
                    continue
                kind, payload = got
                if kind == "step":
                    state.progress(_proxy_step(payload))
                    continue
                if kind == "hub":
                    if w.hub is not None and w.hub.resend_due():
                        out.again()
                    continue
                try:
                    cmd = state.command(decode(payload, ClockCommand))
                    urgent = True
                    msg = Applied(state.update(time.monotonic()), cmd)
                except (MessageError, CommandError) as exc:
                    msg = _refusal(state.allowed, str(exc), payload)
                w.pub_applied.put(encode(msg))
            return True
    except _RunStoppedError:
        return False


def run_realtime_clock(
    session: zenoh.Session,
    run_id: str,
    steps: int,
    period_ns: int,
    expected: set[str],
    life: Lifetime,
) -> bool:
    """Real time: tick 0 fixed once every expected role is alive, every step allowed.

    Args:
        session: the clock's Zenoh session.
        run_id: the run's id (names.name).
        steps: the run's steps.
        period_ns: the tick period, in nanoseconds.
        expected: the roles that must be alive before tick 0 is fixed.
        life: the role's lifetime (stopped from outside).

    Returns:
        True when the proxy reported the last step, False when stopped.
    """
    boot = boot_id()
    try:
        with _clock_of_run(session, run_id, expected, life, hub=False) as w:
            start = time.monotonic_ns() + round(START_S * 1e9)
            done, sent_at = -1, -1.0
            while done < steps - 1:
                now = time.monotonic()
                if now - sent_at >= RESEND_S:
                    tick = Tick(steps - 1, 0.0, start, period_ns, time.monotonic_ns(), boot)
                    w.pub_tick.put(encode(tick))
                    sent_at = now
                got = w.next_event(RESEND_S, life)
                if got is None:
                    continue
                kind, payload = got
                if kind == "step":
                    done = max(done, _proxy_step(payload))
                else:
                    w.pub_applied.put(encode(_refusal(steps - 1, FIXED_PERIOD, payload)))
            return True
    except _RunStoppedError:
        return False
