"""Every message on the wire and in MCAP, each with one typed definition (a msgspec Struct).

Encoding (:func:`encode`), decoding with validation (:func:`decode`) and each channel's JSON
schema (:func:`json_schema`) all come from the classes below; nothing else in testudo writes
or parses a message by hand. msgspec was picked for speed: it decodes and validates a packet
faster than the standard library's json.loads only parses it, and encodes faster than
json.dumps (the figures: docs/performance.md, "Figures behind choices in the code").

Numbers. Floats are written as the shortest text that reads back to the same float64, so a
packet decoded by a receiver holds bit for bit the estimate its sender computed. RFC 8259 JSON
has no NaN or infinity: they are written as ``null``, and a :data:`Num` field reads ``null``
back as None, which :func:`vector` turns into NaN (a diverged state stays NaN in the record).

Field order matters in one place: every message that has a step puts it first, so a recorder
can spot the last step's messages by the prefix ``{"step":K,`` without decoding them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import msgspec
import numpy as np

from testudo.model.errors import InvalidMessageError, MalformedMessageError

Num = float | None  # a number; None (JSON null) stands for NaN or infinity (RFC 8259)


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """Base of every message: immutable, unknown fields refused, defaults left out."""


def vector(values: Sequence[Num]) -> np.ndarray:
    """A float array of a message's numbers, null read back as NaN."""
    return np.array(values, dtype=float)


# --- the control loop (eq. (9)'s data) ---------------------------------------------------------


class Packet(Message):
    """What agent `sender` sends at step k: its estimate x^(k|k) (6) and its last input u(k-1)."""

    step: int
    sender: int
    x_hat: list[Num]
    u_prev: list[Num]


class Drop(Message, array_like=True):
    """A packet the attack dropped: its sender and step, and the models that attacked it."""

    sender: int
    step: int
    by: list[str]


class Delay(Message, array_like=True):
    """A packet of this step sent late: it arrives `steps` steps later (a delay model)."""

    sender: int
    steps: int


class Deceived(Message):
    """Ground truth of a packet a deception attack changed (testudo.agents.deception): the
    packet as its sender sent it, as it was delivered, the attacks that changed it, and for a
    replay the step the delivered content comes from (`source`)."""

    sender: int
    step: int
    attacks: list[str]
    sent: Packet
    delivered: Packet
    source: int | None = None


class Inbox(Message):
    """What the proxy delivers to `receiver` for step k.

    `packets` are the delivered ones (as their senders sent them; with delay models some are
    of earlier steps); `dropped` the senders whose packet the attack dropped and `drops` those
    packets with the models that dropped them; `delayed` this step's packets to `receiver`
    still in flight; `missing` senders that sent nothing (a dead or frozen process); `lost`
    those missing so long that the receiver leaves them out of (9).
    """

    step: int
    receiver: int
    packets: list[Packet]
    dropped: list[int]
    missing: list[int] = []
    lost: list[int] = []
    drops: list[Drop] = []
    delayed: list[Delay] = []
    deceived: list[Deceived] = []


class Verdict(Message):
    """Receiver i's chi-square test of one packet (testudo.agents.detector): the sender, the
    packet's step, its age against the last accepted packet, the statistic, the threshold,
    the residual's rank, and whether it was accepted (a first packet: untested, accepted)."""

    sender: int
    step: int
    age: int
    statistic: Num
    threshold: Num
    accepted: bool
    rank: int | None = None


class State(Message):
    """Agent i at step k after it computed u(k): true x(k), z(k) (3), x^(k|k) (6), u(k) (9)."""

    step: int
    agent: int
    x: list[Num]
    z: list[Num]
    x_hat: list[Num]
    u: list[Num]
    verdicts: list[Verdict] = []  # [protocol] detector: its test of each packet it used


# --- the wire: one message per process, stream and step ----------------------------------------


class PacketBatch(Message):
    """One agent process's packets of step k, one per agent it hosts, by id: the only thing
    it puts per step towards the proxy (a process of one agent puts a batch of one)."""

    step: int
    packets: list[Packet]
    sent_ns: int | None = None  # real time: when it was put, on the sender's clock


class StateBatch(Message):
    """One agent process's state records of step k, one per agent it hosts, by id."""

    step: int
    states: list[State]


class InboxBatch(Message):
    """The proxy's inboxes of step k to one agent process, one per follower it hosts, by id."""

    step: int
    inboxes: list[Inbox]
    sent_ns: int | None = None  # real time: when its packets' sender put them (its clock)
    # real time, ns since tick 0 on the proxy's clock: when the proxy took the packet batch
    # in (its subscriber's callback), when it put this batch, and how long the attack held it
    proxy_in_ns: int | None = None
    proxy_out_ns: int | None = None
    hold_ns: int | None = None


class _PacketsView(msgspec.Struct, forbid_unknown_fields=True):
    step: int
    packets: list[msgspec.Raw]
    sent_ns: int | None = None


class _StatesView(msgspec.Struct, forbid_unknown_fields=True):
    step: int
    states: list[msgspec.Raw]


class _InboxesView(msgspec.Struct, forbid_unknown_fields=True):
    step: int
    inboxes: list[msgspec.Raw]
    sent_ns: int | None = None


class _Sender(msgspec.Struct):
    sender: int


class _Agent(msgspec.Struct):
    agent: int


class _Receiver(msgspec.Struct):
    receiver: int


# batch -> (its view with each message's bytes untouched, the list's field, the id's reader)
_VIEWS: dict[Any, tuple[Any, str, Any, str]] = {
    PacketBatch: (_PacketsView, "packets", _Sender, "sender"),
    StateBatch: (_StatesView, "states", _Agent, "agent"),
    InboxBatch: (_InboxesView, "inboxes", _Receiver, "receiver"),
}


def split(payload: bytes, kind: Any) -> tuple[int, list[tuple[int, bytes]]]:
    """A batch's step and its messages as (agent, the message's own bytes), in batch order.

    The bytes are the batch's slice of each message, not decoded and encoded again: exactly
    what `encode` of that message gives, so a recorder keeps one channel per agent with the
    bytes it always had. Of each message only its agent (sender, agent or receiver) is read.
    Raises MessageError for a payload that is not such a batch, or a message without its id.
    """
    view, field, head, name = _VIEWS[kind]
    batch = decode(payload, view)
    out = []
    for raw in getattr(batch, field):
        data = bytes(raw)
        out.append((getattr(decode(data, head), name), data))
    return batch.step, out


class ProxyStep(Message):
    """The proxy's record of step k: receivers attacked, packets sent, dropped and delivered.

    `sent` counts the packets of step k that came; `dropped` and `delivered` the packets that
    reached their receiver's step k (with delays, some were sent earlier), `delayed` the
    packets of step k sent late and `in_flight` those still on their way after step k, so that
    over steps 0..k: sent = dropped + delivered + in_flight. `dropped_by` counts the drops per
    attacking model ("bernoulli", "schedule", "forced", or a model's name; a packet two models
    attacked counts for both). `hits`: per loss model the units it attacked at step k,
    [receiver] or [sender, receiver], whether or not a packet was there to drop (a plug-in
    attacker's: the units it dropped, after the budget's clip). `clipped`: per plug-in
    attacker the units it asked to drop and the budget spared (asked = hits + clipped,
    done = hits). `dropped_edges` ([sender, receiver]) only for link-scope
    attacks; `missing` senders whose packet never came.
    """

    step: int
    attacked: list[int]
    sent: int
    dropped: int
    delivered: int
    dropped_edges: list[tuple[int, int]] | None = None
    missing: list[int] = []
    delayed: int = 0
    in_flight: int = 0
    dropped_by: dict[str, int] = {}
    hits: dict[str, list[list[int]]] = {}
    clipped: dict[str, list[list[int]]] = {}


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


class Tick(Message):
    """The clock's permission: agents may run every step up to `step`.

    `hz` is the clock's pace at that moment (0, left out on the wire: as fast as lockstep
    goes), so a dashboard or a replay knows the run's real pace from any tick.
    """

    step: int
    hz: float = 0.0
    # Real time (docs/realtime.md): tick 0 at `start_ns` and one tick each `period_ns`, on
    # the clock's time.monotonic_ns(), which it read at `sent_ns` on the host `boot`.
    start_ns: int | None = None
    period_ns: int | None = None
    sent_ns: int | None = None
    boot: str | None = None


# --- real time: the fates of packets and the timing of steps (docs/realtime.md) ---------------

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


# --- live commands -------------------------------------------------------------------------------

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


# --- the run's own record ------------------------------------------------------------------------

RejectionCode = Literal[
    "too_large",
    "not_json",
    "schema",
    "non_finite",
    "bad_key",
    "unknown",
    "mismatch",
    "past",
    "future",
    "duplicate",
    "not_hosted",
]


class Formation(Message):
    """The formation at step k, derived by the recorder for plots (Foxglove's Plot panel).

    `errors[f]` is e_i(k) = ||z_i(k) - z_0(k) - f_i||^2 of follower i = f + 1 on z (3),
    `mean_error` their mean (Definition 1), `attacked[i]` is alpha_i(k) of agent i (1: the
    proxy dropped its inbound packets).
    """

    step: int
    errors: list[Num]
    mean_error: Num
    attacked: list[int]


class Rejected(Message):
    """A payload the proxy refused (testudo.network.guard), with its key and code."""

    step: int
    code: RejectionCode
    key: str
    text: str


class ReceiverAttack(Message):
    """One receiver's attack rates: nominal alpha, effective (burst bound), measured."""

    nominal: float
    effective: float
    measured: float
    longest_burst: int


class ProxySummary(Message):
    """The proxy's end-of-run report."""

    steps: int
    max_burst: int
    receivers: dict[str, ReceiverAttack]
    rejected: dict[str, int] = {}
    missing_steps: dict[str, int] = {}
    start_step: int = 0


EventKind = Literal["started", "exited", "died", "restarted", "missing", "rejoined",
                    "partitioned", "reconnected"]  # fmt: skip


class Event(Message):
    """A process of the run came or went (from the launcher), an agent went missing, or a
    host's link was cut or restored (role host/<name>, `run --hosts`)."""

    event: EventKind
    role: str
    time: float
    pid: int | None = None
    code: int | None = None
    step: int | None = None
    agent: int | None = None


class ScenarioReply(Message):
    """What the run's scenario queryable answers: the TOML text and the run's overrides, and
    the source of its [protocol] controller file (so an agent on another host runs it too),
    and of its [[attack.plugin]] files, by reference (so does a proxy)."""

    toml: str
    path: str
    steps: int
    seed: int
    controller_source: str | None = None
    processes: list[list[int]] | None = None  # the agents of each agent process, fixed at launch
    realtime: bool = False  # the run's mode is real time, whatever the file says (--realtime)
    attacker_sources: dict[str, str] | None = None  # plug-in attacker ref -> its file's source


# --- encoding, decoding, schemas -----------------------------------------------------------------

_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[Any, msgspec.json.Decoder] = {}


def encode(msg: Message) -> bytes:
    """The JSON bytes of one message."""
    return _ENCODER.encode(msg)


def decode(payload: bytes, kind: Any) -> Any:
    """Decode and validate `payload` as `kind` (a Message class or a union of them).

    Raises InvalidMessageError naming the field ("Expected `int`, got `str` - at `$.step`"), or
    MalformedMessageError for bytes that are not JSON (both are testudo.model.errors.MessageError).
    """
    dec = _DECODERS.get(kind)
    if dec is None:
        dec = _DECODERS[kind] = msgspec.json.Decoder(kind)
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise InvalidMessageError(str(exc)) from None
    except msgspec.DecodeError as exc:
        raise MalformedMessageError(str(exc)) from None


_UNION_TITLES = {AttackCommand: "testudo.AttackCommand", ClockCommand: "testudo.ClockCommand",
                 HostCommand: "testudo.HostCommand"}  # fmt: skip


def json_schema(kind: Any) -> dict[str, Any]:
    """The JSON schema of `kind` with every $ref inlined (MCAP viewers want no $ref)."""
    raw = msgspec.json.schema(kind)
    if kind in _UNION_TITLES:
        raw["title"] = _UNION_TITLES[kind]
    defs = raw.pop("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, dict):
            if "$ref" in node:
                name = node["$ref"].rsplit("/", 1)[-1]
                return inline({**defs[name], "title": f"testudo.{name}"})
            return {k: inline(v) for k, v in node.items() if k != "discriminator"}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    return inline(raw)


def _plain(obj: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (for json_text)."""
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON")


_TEXT_ENCODER = msgspec.json.Encoder(enc_hook=_plain)


def json_text(obj: Any) -> str:
    """Any JSON-like value (a command's --json report) as RFC 8259 text: NaN and infinity
    become null, as on the wire."""
    return _TEXT_ENCODER.encode(obj).decode()
