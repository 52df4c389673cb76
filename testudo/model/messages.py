"""Every message on the wire and in MCAP, each with one typed definition (a msgspec Struct).

Here: the control loop's messages, the wire's batches, the run's own record and each channel's
JSON schema (:func:`json_schema`). The base class and the codec (:func:`encode`, :func:`decode`
with validation) are testudo/model/message_base.py, the real-time fates and step timings
testudo/model/realtime_messages.py, the live commands testudo/model/live_commands.py; this
module re-exports all of them, so every message is imported from here. Nothing else in testudo
writes or parses a message by hand. msgspec was picked for speed: it decodes and validates a
packet faster than the standard library's json.loads only parses it, and encodes faster than
json.dumps (the figures: docs/performance.md, "Figures behind choices in the code").

Numbers. Floats are written as the shortest text that reads back to the same float64; a
number that is not finite is written as ``null`` and read back as NaN (message_base.py).

Field order matters in one place: every message that has a step puts it first, so a recorder
can spot the last step's messages by the prefix ``{"step":K,`` without decoding them.
"""

from __future__ import annotations

from typing import Any, Literal

import msgspec

from testudo.model.live_commands import Applied as Applied
from testudo.model.live_commands import AttackCommand as AttackCommand
from testudo.model.live_commands import ClockCommand as ClockCommand
from testudo.model.live_commands import Cut as Cut
from testudo.model.live_commands import Enable as Enable
from testudo.model.live_commands import HostCommand as HostCommand
from testudo.model.live_commands import LinkRate as LinkRate
from testudo.model.live_commands import Mode as Mode
from testudo.model.live_commands import Pace as Pace
from testudo.model.live_commands import Pause as Pause
from testudo.model.live_commands import Resume as Resume
from testudo.model.live_commands import SetAttack as SetAttack
from testudo.model.live_commands import SetMode as SetMode
from testudo.model.live_commands import Stall as Stall
from testudo.model.live_commands import StepOnce as StepOnce
from testudo.model.live_commands import StopAll as StopAll
from testudo.model.live_commands import SwitchModel as SwitchModel
from testudo.model.live_commands import TuneModel as TuneModel
from testudo.model.message_base import Message as Message
from testudo.model.message_base import Num as Num
from testudo.model.message_base import decode as decode
from testudo.model.message_base import encode as encode
from testudo.model.message_base import json_text as json_text
from testudo.model.message_base import vector as vector
from testudo.model.realtime_messages import AgentStep as AgentStep
from testudo.model.realtime_messages import AttackerSight as AttackerSight
from testudo.model.realtime_messages import ClockName as ClockName
from testudo.model.realtime_messages import Fate as Fate
from testudo.model.realtime_messages import PacketFate as PacketFate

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


# --- schemas ------------------------------------------------------------------------------------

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
