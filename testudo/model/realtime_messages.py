"""Real-time messages: the fate of every packet and the timing of every agent step, and what
the plug-in attackers saw when the proxy decided a step (docs/realtime.md).

A lockstep run has none of them. testudo/model/messages.py re-exports every name here.
"""

from __future__ import annotations

from typing import Literal

from testudo.model.message_base import Message

Fate = Literal["on_time", "late", "dropped", "held"]
ClockName = Literal["virtual", "monotonic"]


class PacketFate(Message):
    """The fate of the packet of step k on the edge sender -> receiver, as its receiver saw it.

    Times are nanoseconds on `clock` ("virtual": the in-process model's time, tick k at
    k * period; "monotonic": the host's time.monotonic_ns()): `sent_ns` when the sender
    published it, `arrival_ns` when it reached the receiver (None: dropped, or held to the
    end of the run), `deadline_ns` the receiver's deadline of step k. `fate`: on_time (by the
    deadline), late (after it), dropped (by an attack), held (by a latency attack, never
    arrived). `used`: the receiver's step whose inbox it joined (k when on time; with
    late = "use" a later step; None: never used).

    The hops of a process run (None in older and virtual records): `proxy_in_ns` when the
    proxy took it in, `proxy_out_ns` when the proxy put it on, `hold_ns` how long the attack
    held it in between (a latency draw, an [[attack.delay]]'s periods), so that
    arrival - sent = (proxy_in - sent) + (proxy_out - proxy_in - hold) + hold
    + (arrival - proxy_out). One host's processes read one CLOCK_MONOTONIC; across hosts
    only proxy_out - proxy_in is an interval of one clock.
    """

    step: int
    sender: int
    receiver: int
    fate: Fate
    sent_ns: int
    deadline_ns: int
    clock: ClockName
    arrival_ns: int | None = None
    used: int | None = None
    proxy_in_ns: int | None = None
    proxy_out_ns: int | None = None
    hold_ns: int | None = None


class AgentStep(Message):
    """Agent i's step k in time: its tick, when its computation began and ended (None: the
    step was missed, the process frozen), and whether it overran (ended after the next tick,
    or missed). Nanoseconds on `clock`, as :class:`PacketFate`."""

    step: int
    agent: int
    tick_ns: int
    clock: ClockName
    begin_ns: int | None = None
    end_ns: int | None = None
    missed: bool = False
    overrun: bool = False
    cpu_ns: int | None = None  # the CPU time its process used over the step (a process run)


class AttackerSight(Message):
    """Real time: what the plug-in attackers saw when the proxy decided step k
    (testudo.agents.plugin_sight.RealtimeSight), so that `simulate --fates` shows them the same.

    `senders`: the agents whose packet of step k had crossed the proxy then (the step's first
    packet and those taken before it); `truth`: per agent, the step of the newest true state
    the proxy had then (-1: none yet), only when a plug-in sees "truth".
    """

    step: int
    senders: list[int]
    truth: list[int] | None = None
