"""The receiver's guard: decide whether a payload holds packets of protocol (9).

A receiver of packets (the proxy) takes, for each step k, at most one packet
{k, x^_j(k|k), u_j(k-1)} from each agent j, in the packet batch of the process hosting j
(names.packets(run, P), :meth:`PacketGuard.check_batch`: the process is the principal, and
the access control lets only P put on its key). Whatever else arrives is rejected with a
short stable code, counted per code, and never raises; a batch's good packets are taken
even when others in it are refused:

============  ==================================================================
code          what arrived
============  ==================================================================
too_large     more than `max_bytes` bytes (checked before parsing)
not_json      bytes that are not JSON (garbage, bad UTF-8, a NaN literal)
schema        JSON that is not a packet (testudo.model.messages names the field), a number out of
              float64 range, or vectors of the wrong length
non_finite    null (a non-finite number, see testudo.model.messages) in x_hat or u_prev
bad_key       a key that is not .../process/<P>/packets (:meth:`check`: .../agent/<j>/packet)
unknown       a process P not of the run, or a sender j that is not an agent of the scenario
mismatch      (:meth:`check`) a `sender` field other than the j of the key it came on
not_hosted    a packet in P's batch for an agent that P does not host (a forgery)
past          a step before the one being collected
future        a step after the newest one the clock allows
duplicate     a second packet of one sender for one step
============  ==================================================================
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from typing import get_args

from testudo.logformat import names
from testudo.model.errors import InvalidMessageError, MalformedMessageError
from testudo.model.messages import Packet, PacketBatch, RejectionCode, decode, split
from testudo.model.scenario import Scenario

CODES: tuple[str, ...] = get_args(RejectionCode)
MAX_KEYS = 4096  # keys whose parse is kept (a flood of made-up keys is parsed each time)


@dataclasses.dataclass(frozen=True)
class Rejection:
    """Why a payload or a packet was refused: a stable code and one line for a log."""

    code: RejectionCode
    text: str  # one line for a log or the MCAP record


@dataclasses.dataclass(frozen=True, eq=False)
class Verdict:
    """Either an accepted packet or a rejection (of a "past" packet: with the packet)."""

    packet: Packet | None = None
    rejection: Rejection | None = None

    @property
    def ok(self) -> bool:
        """Whether the payload was accepted."""
        return self.rejection is None


class PacketGuard:
    """Validates packet payloads for one receiver; counts what it refuses.

    Args:
        scenario: gives the agent ids that may send.
        n: state dimension of x_hat (the scenario's dynamics.n).
        m: input dimension of u_prev (the scenario's dynamics.m).
        max_bytes: larger payloads are refused before parsing (a batch: this times the
            agents of its process).
        finite: refuse NaN and infinities.
        processes: process name -> the agents it hosts (default: one process per agent).
    """

    def __init__(
        self,
        scenario: Scenario,
        n: int,
        m: int,
        *,
        max_bytes: int = 65536,
        finite: bool = True,
        processes: Mapping[str, Collection[int]] | None = None,
    ) -> None:
        self.n, self.m, self.max_bytes, self.finite = n, m, max_bytes, finite
        self.senders = frozenset(scenario.agent_ids)
        if processes is None:
            processes = {names.process_name([i]): [i] for i in scenario.agent_ids}
        self.processes = {p: frozenset(ids) for p, ids in processes.items()}
        self.counts: Counter[str] = Counter()
        self.accepted = 0
        self._seen: dict[int, set[int]] = {}  # step -> senders accepted for it
        self._swept = -1  # the step up to which _seen was cleared
        self._keys: dict[str, tuple[str, ...]] = {}  # key -> names.parse's parts

    @property
    def rejected(self) -> int:
        """How many payloads and packets were refused so far, all codes together."""
        return sum(self.counts.values())

    def _no(self, code: str, text: str, packet: Packet | None = None) -> Verdict:
        self.counts[code] += 1
        return Verdict(packet, Rejection(code, text))

    def check(self, payload: bytes, key: str, step: int, newest: int | None = None) -> Verdict:
        """Judge `payload` received on `key` while collecting `step`.

        Args:
            payload: the sample's bytes.
            key: the key it arrived on (names.packet(run, j)).
            step: the step being collected; earlier steps are "past".
            newest: the newest step senders may be at (the clock's permission), default
                `step`; later steps are "future".
        """
        try:
            return self._check(payload, key, step, step if newest is None else newest)
        except Exception as exc:  # the guard never raises: anything unforeseen is "schema"
            return self._no("schema", f"unreadable packet: {type(exc).__name__}")

    def check_batch(
        self,
        payload: bytes,
        key: str,
        step: int,
        newest: int | None = None,
        *,
        needless: Callable[[Packet], bool] | None = None,
    ) -> list[Verdict]:
        """Judge a packet batch received on `key` (names.packets(run, P)) while collecting
        `step`: one verdict per packet in it, or a single rejection for a payload that is not
        a batch of a process of the run. Arguments as :meth:`check`; a valid packet of P's
        for which `needless` is True (a copy put again that the caller has or no longer
        needs) gets no verdict and is not counted."""
        newest = step if newest is None else newest
        try:
            return self._check_batch(payload, key, step, newest, needless)
        except Exception as exc:  # never raises, as check()
            return [self._no("schema", f"unreadable batch: {type(exc).__name__}")]

    def _check_batch(
        self, payload: bytes, key: str, step: int, newest: int, needless
    ) -> list[Verdict]:
        parts = self._keys.get(key)
        if parts is None:
            try:
                _run, parts = names.parse(key)
            except ValueError:
                parts = ()
            if len(self._keys) < MAX_KEYS:  # a process's key, seen each step: parse it once
                self._keys[key] = parts
        if len(parts) != 3 or parts[0] != "process" or parts[2] != "packets":
            return [self._no("bad_key", f"{key!r} is not a process's packets key")]
        hosted = self.processes.get(parts[1])
        if hosted is None:
            return [self._no("unknown", f"process {parts[1]!r} is not a process of the run")]
        if len(payload) > self.max_bytes * len(hosted):
            return [
                self._no("too_large", f"{len(payload)} bytes > {len(hosted)} x {self.max_bytes}")
            ]
        try:
            # a valid batch in one decode; any other is judged packet by packet (a bad one
            # refused, the rest delivered): three decodes a packet were most of this check
            packets = decode(payload, PacketBatch).packets
        except (MalformedMessageError, InvalidMessageError):
            try:
                _step, items = split(payload, PacketBatch)
            except MalformedMessageError as exc:
                return [self._no("not_json", str(exc).splitlines()[0][:120])]
            except InvalidMessageError as exc:
                return [self._no("schema", str(exc).splitlines()[0][:120])]
            packets = [self._packet(data) for _j, data in items]
        out = []
        for v in packets:
            if isinstance(v, Packet):
                v = self._valid(v)
            if isinstance(v, Verdict):
                out.append(v)
            elif v.sender not in self.senders:
                out.append(
                    self._no("unknown", f"sender {v.sender} is not an agent of the scenario")
                )
            elif v.sender not in hosted:
                out.append(
                    self._no(
                        "not_hosted", f"sender {v.sender}: process {parts[1]} does not host it"
                    )
                )
            elif needless is None or not needless(v):
                out.append(self._in_time(v, step, newest))
        return out

    def _packet(self, payload: bytes) -> Packet | Verdict:
        """The packet in `payload`, or the rejection of what it holds instead."""
        try:
            p = decode(payload, Packet)
        except MalformedMessageError as exc:
            return self._no("not_json", str(exc).splitlines()[0][:120])
        except InvalidMessageError as exc:
            return self._no("schema", str(exc).splitlines()[0][:120])
        return self._valid(p)

    def _valid(self, p: Packet) -> Packet | Verdict:
        """p, or the rejection of its vectors' sizes or non-finite numbers."""
        for field, v, size in (("x_hat", p.x_hat, self.n), ("u_prev", p.u_prev, self.m)):
            if len(v) != size:
                return self._no("schema", f"{field}: expected a list of {size} numbers")
        if self.finite and (None in p.x_hat or None in p.u_prev):
            return self._no("non_finite", "x_hat or u_prev holds null (NaN or infinity)")
        return p

    def _check(self, payload: bytes, key: str, step: int, newest: int) -> Verdict:
        if len(payload) > self.max_bytes:
            return self._no("too_large", f"{len(payload)} bytes > {self.max_bytes}")
        p = self._packet(payload)
        if isinstance(p, Verdict):
            return p
        try:
            _run, parts = names.parse(key)
        except ValueError:
            parts = ()
        if len(parts) != 3 or parts[0] != "agent" or parts[2] != "packet":
            return self._no("bad_key", f"{key!r} is not an agent's packet key")
        j = int(parts[1]) if parts[1].isdecimal() else None
        if j not in self.senders:
            return self._no("unknown", f"sender {parts[1]!r} is not an agent of the scenario")
        if p.sender != j:
            return self._no("mismatch", f"sender {p.sender} on agent {j}'s key")
        return self._in_time(p, step, newest)

    def _in_time(self, p: Packet, step: int, newest: int) -> Verdict:
        """Accept p unless its step is past, future, or a second one of its sender."""
        j = p.sender
        if p.step < step:
            return self._no("past", f"step {p.step} < {step}", p)  # the proxy looks at it
        if p.step > newest:
            return self._no("future", f"step {p.step} > {newest}")
        if step > self._swept:  # past steps are refused anyway: keep memory flat (once a step)
            for old in [k for k in self._seen if k < step]:
                del self._seen[old]
            self._swept = step
        seen = self._seen.setdefault(p.step, set())
        if j in seen:
            return self._no("duplicate", f"second packet of agent {j} for step {p.step}")
        seen.add(j)
        self.accepted += 1
        return Verdict(packet=p)
