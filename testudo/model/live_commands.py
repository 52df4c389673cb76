"""The live commands: to the proxy (attacks on and off, new parameters, a stall), to the
clock (pause, resume, one step, pace), to the launcher (a host's link cut or reshaped), and
:class:`Applied`, a command as its receiver applied it.

Each command is tagged by its ``op`` field, so a union of them (:data:`AttackCommand`,
:data:`ClockCommand`, :data:`HostCommand`) decodes to the right class.
testudo/model/messages.py re-exports every name here.
"""

from __future__ import annotations

from typing import Literal

from testudo.model.message_base import Message

Mode = Literal["auto", "force", "off"]


class SetMode(Message, tag_field="op", tag="agent"):
    """Receiver `agent`: attacked as the scenario says (auto), at every step (force), or never."""

    agent: int
    mode: Mode


class SetAttack(Message, tag_field="op", tag="set"):
    """New Bernoulli parameters: alpha and / or the burst bound d."""

    probability: float | None = None
    max_burst: int | None = None


class StopAll(Message, tag_field="op", tag="stop_all"):
    """Every attack off (and every receiver back to auto) until Enable."""


class Enable(Message, tag_field="op", tag="enable"):
    """Attacks on again after StopAll."""


class SwitchModel(Message, tag_field="op", tag="model"):
    """A fault model ([[attack.markov]], ...) on or off, for one receiver or (None) all."""

    model: str
    on: bool
    target: int | None = None


class TuneModel(Message, tag_field="op", tag="tune"):
    """New parameters of a fault model, checked by the scenario file's rules."""

    model: str
    values: dict[str, float | str]


class Stall(Message, tag_field="op", tag="stall"):
    """Real time: freeze agent `agent`'s process for `ms` milliseconds, from now."""

    agent: int
    ms: float


AttackCommand = SetMode | SetAttack | StopAll | Enable | SwitchModel | TuneModel | Stall


class Cut(Message, tag_field="op", tag="partition"):
    """`run --hosts`: host `host`'s link down for `ms` milliseconds, from now."""

    host: str
    ms: float


class LinkRate(Message, tag_field="op", tag="link"):
    """`run --hosts`: host `host`'s uplink and downlink shaped anew (tbf), from now."""

    host: str
    rate_mbit: float
    queue_kb: float | None = None  # None: the link's queue as it is


HostCommand = Cut | LinkRate  # to the launcher, which owns the hosts' links


class Pause(Message, tag_field="op", tag="pause"):
    """Hold the clock's permission where it is."""


class Resume(Message, tag_field="op", tag="resume"):
    """Let the clock run again."""


class StepOnce(Message, tag_field="op", tag="step"):
    """One more step while paused."""


class Pace(Message, tag_field="op", tag="pace"):
    """Steps per second (0: as fast as lockstep goes)."""

    hz: float


ClockCommand = Pause | Resume | StepOnce | Pace


class Applied(Message):
    """A command as its receiver (the proxy or the clock) applied it, at step `step`.

    A command that could not be applied keeps its text in `raw` and the reason in `error`.
    """

    step: int
    command: (
        SetMode
        | SetAttack
        | StopAll
        | Enable
        | SwitchModel
        | TuneModel
        | Stall
        | Pause
        | Resume
        | StepOnce
        | Pace
        | None
    ) = None
    error: str | None = None
    raw: str | None = None
