"""The recorder: every sample on testudo/<run_id>/** into run.mcap (testudo/logformat/mcap_log.py).

The wire carries one batch per agent process, stream and step (names.packets, states,
inboxes); the record stays per agent: each batch is split (testudo.model.messages.split: the
messages' own bytes, not decoded and encoded again) onto the channels agent/<i>/packet,
agent/<i>/state and agent/<i>/inbox, so Foxglove, `analyze`, `replay` and the salvage read
what they always read. A batch that does not split, or holds a message for an agent its
process does not host (a forgery the proxy refuses), is also written whole on its own key.

Zenoh's callback copies each sample's key and bytes into a bounded queue (:class:`Backlog`)
and stamps it (log_time = time.time_ns() on receipt); the writer thread takes them from there
and puts them into the file, one channel per key, the scenario's TOML as metadata; with
`segment_bytes` it rolls to run.001.mcap, ... once a file holds that many bytes
(testudo/logformat/mcap_log.py: bounded index memory for very long runs). From the states and
the proxy's records it derives the Foxglove-native channels (testudo/logformat/foxglove.py:
the formation as a foxglove.SceneUpdate, the formation error and attack state per step).
Its McapLog keeps a tally of what it wrote (testudo.logformat.tally: messages, complete steps,
the last step's states, the proxy's sums and summary) and puts it in the file's metadata at
the end: the launcher's summary reads that, not the record.
A copy put again (network/reconnect.py: after the hub's death, or by the agents for a restarted
proxy) is written only if this key's last RECENT messages do not hold it already: nothing lost
in the outage is missing from the file, and nothing is in it twice. On the per-step streams
(packets, inboxes, states, the proxy's step records: each message names its step) the same
holds for any message, marked or not: a restarted proxy starts at the step after the last one
the launcher saw, and may make again, byte for byte, a step the file has already.
When told to stop (SIGTERM / SIGINT / the launcher's death) it keeps writing until it has seen
the last step's messages (every agent's state of step T-1 and the proxy's summary) and the
stream has settled for SETTLE_S, or until it has been quiet for QUIET_S (a run stopped
mid-way), at most DRAIN_S, then finalises the file.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from pathlib import Path

import zenoh

from testudo.logformat import names
from testudo.logformat.foxglove import DerivedChannels
from testudo.logformat.mcap_log import McapLog
from testudo.logformat.names import SPLIT, message_type
from testudo.logformat.tally import RecordTally
from testudo.model.errors import MessageError
from testudo.model.messages import Inbox, Packet, ProxyStep, State, split
from testudo.model.scenario import Scenario
from testudo.network.reconnect import is_copy
from testudo.network.role import Lifetime, declare_alive

QUIET_S = 0.5
SETTLE_S = 0.2
DRAIN_S = 10.0
# What the writer may lag behind: beyond, the callback waits and BLOCK back-pressure slows the
# run instead of the recorder growing (a 65,536-sample channel held ~70 MB of backlog when the
# cores were loaded, a soak found). Samples are copied out at once: a sample kept in Zenoh's
# own FIFO channel can hold a whole receive buffer (with batches, 8,192 of them held 300 MB in
# a 30,000-step soak of 4 agents, ~37 KB a sample), and a channel small enough for that (256)
# pushed back so early that agents closing their sessions lost their last state batches (an
# N = 200 run in 21 processes: 100 of 6,030 states missing, 1 run in 2).
BACKLOG_SAMPLES = 1 << 13
BACKLOG_BYTES = 64 << 20
WAKE_SAMPLES = 64  # queued samples that wake the writer at once (else it looks every WAKE_S)
WAKE_S = 0.005
RECENT = 160  # per key: the messages a copy is looked for in (> what a role puts again)
ONCE = (Packet, Inbox, State, ProxyStep)  # streams on which the same bytes twice are a copy


class Recorder:
    """Records run `run_id` to `path` from an open session until `finish()`."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        sc: Scenario,
        path: str | Path,
        *,
        segment_bytes: int = 0,
        precision_horizon: int | None = None,
        processes: list[list[int]] | None = None,
        speed: float | None = None,
    ) -> None:
        """`processes`: the agents of each agent process, as the launcher fixed them (into
        the "run" metadata); `speed`: a real-time run at that speed (its timing into the
        metadata, and every agent's AgentStep of the last step among the last messages)."""
        self.run_id = run_id
        self._session = session
        self._complete_token: zenoh.LivelinessToken | None = None
        info = {
            "run_id": run_id,
            "source": "run",
            "seed": sc.run.seed,
            "steps": sc.run.steps,
            "scenario_path": sc.path,
            # The float64 horizon K of these absolute coordinates (agents/precision.py).
            "precision_horizon": precision_horizon,
            "processes": processes,
        }
        if speed is not None:
            period = round(sc.run.dt * 1e9 / speed)  # as testudo.agents.timing.Timing.of
            info["timing"] = {"mode": "realtime", "period_ms": period / 1e6, "period_ns": period,
                              "deadline": sc.run.deadline, "late": sc.run.late,
                              "clock": "monotonic", "speed": speed}  # fmt: skip
        self.log = McapLog(path, scenario_text=sc.text, run_info=info, controller=sc.controller,
                           attackers=sc.attack.plugin, segment_bytes=segment_bytes,
                           tally=RecordTally(run_id, len(sc.agents)))  # fmt: skip
        self.derived = DerivedChannels(sc, run_id)  # the Foxglove-native channels
        self._last_prefix = b'{"step":%d,' % (
            sc.run.steps - 1
        )  # testudo.model.messages: step first
        # The last step is complete when every state, the proxy's step record and its summary
        # are in: waiting for the summary alone once ended an N = 1000 run one record short.
        self._finals = {names.state(run_id, a.id) for a in sc.agents} | {
            names.proxy_step(run_id),
            names.proxy_summary(run_id),
        }
        if speed is not None:
            self._finals |= {names.agent_step(run_id, a.id) for a in sc.agents}
        self._seen_final: set[str] = set()
        self._channels: dict[str, _Channel] = {}  # key -> what the writer keeps of it
        self.copies = 0  # copies not written: they were in the file already
        self._split: dict[tuple[str, int], _Channel] = {}  # (stream, agent) -> its channel
        # process name -> its agents (a batch of any other process is written whole)
        self._hosts = {names.process_name(g): frozenset(g) for g in processes or ()}
        self._assigned = processes is not None
        self.last_receipt = time.monotonic()
        # Bounded: a writer that falls this far behind slows the router's link to us (BLOCK)
        # instead of growing without limit; nothing is dropped either way.
        self._backlog = Backlog(BACKLOG_SAMPLES, BACKLOG_BYTES)
        self._sub = session.declare_subscriber(names.name(run_id, "**"), self._on_sample)
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()
        self._token = declare_alive(session, run_id, "recorder")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        self._backlog.put((str(sample.key_expr), payload, is_copy(sample), time.time_ns()))

    def _write_loop(self) -> None:
        take = self._backlog.take
        while True:
            items = take()
            if items is None:  # closed, and every sample taken
                return
            self.last_receipt = time.monotonic()  # once a batch, not once a sample
            for key, payload, copy, t in items:
                stream = key.rsplit("/", 1)[-1]
                if stream not in SPLIT or not self._split_batch(key, stream, payload, t, copy):
                    self._keep(key, payload, t, copy)
            self.last_receipt = time.monotonic()

    def _split_batch(self, key: str, stream: str, payload: bytes, t: int, copy: bool) -> bool:
        """Write a batch's messages on their agents' channels; False if it must also be
        written whole (it does not split, or names an agent its process does not host)."""
        process = key.rsplit("/", 2)[-2]
        hosts = self._hosts.get(process)
        if hosts is None:  # not of the assignment; without one, as its name says
            try:
                ids = () if self._assigned else names.process_ids(process)
            except ValueError:
                ids = ()
            hosts = self._hosts[process] = frozenset(ids)
        try:
            _step, items = split(payload, message_type(key))
        except MessageError:
            return False
        whole = True
        per = SPLIT[stream]
        for agent, data in items:
            if agent not in hosts:
                whole = False
                continue
            ch = self._split.get((per, agent))
            if ch is None:
                ch = self._split[(per, agent)] = self._channel(
                    names.name(self.run_id, "agent", agent, per)
                )
            self._keep_on(ch, data, t, copy)
        return whole

    def _channel(self, key: str) -> _Channel:
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = _Channel(
                key, message_type(key) in ONCE, self.derived.wants(key), key in self._finals
            )
        return ch

    def _keep(self, key: str, payload: bytes, t: int, copy: bool) -> None:
        self._keep_on(self._channel(key), payload, t, copy)

    def _keep_on(self, ch: _Channel, payload: bytes, t: int, copy: bool) -> None:
        """Write one message unless it is a copy of one of this channel's last RECENT."""
        recent = ch.recent
        h = hash(payload)
        if h in recent and (ch.once or copy):
            self.copies += 1
            return
        recent[h] = None
        if len(recent) > RECENT:
            del recent[next(iter(recent))]  # the oldest
        key = ch.key
        self.log.write(key, payload, t)
        if ch.derived:
            for topic, data in self.derived.feed(key, payload, t):
                self.log.write(topic, data, t)
        if ch.final and self._is_final(key, payload):
            self._seen_final.add(key)
            if self._complete_token is None and self.complete:
                # the proxy and the agents close their sessions only after this (or a
                # deadline): a closing session drops what it still queues for the hub
                self._complete_token = declare_alive(
                    self._session, self.run_id, names.RECORD_COMPLETE
                )

    def _is_final(self, key: str, payload: bytes) -> bool:
        return key.endswith("/summary") or payload.startswith(self._last_prefix)

    @property
    def complete(self) -> bool:
        """True once the last step's states, proxy step record and summary are in the file."""
        return self._seen_final >= self._finals

    def finish(self, *, drain: float = DRAIN_S) -> int:
        """Wait for the last messages (or quiet), finalise the file; returns messages written."""
        deadline = time.monotonic() + drain
        self._token.undeclare()
        asked = time.monotonic()
        while time.monotonic() < deadline:
            now = time.monotonic()
            # quiet since the later of the last sample and the stop request (in-flight ones)
            quiet = now - max(self.last_receipt, asked)
            # the last step is in and the launcher's last events are through, or nothing comes
            if quiet > (SETTLE_S if self.complete else QUIET_S):
                break
            time.sleep(0.02)  # polling the writer's progress, bounded by the deadline
        self._sub.undeclare()
        self._backlog.close()  # the writer takes what is left, then ends
        self._thread.join()
        if self._complete_token is not None:
            self._complete_token.undeclare()
        self.log.close()
        return self.log.count


@dataclasses.dataclass(eq=False)
class _Channel:
    """One key of the file, as the writer keeps it: the hashes of its last RECENT messages (in
    order), whether the same bytes twice are a copy (ONCE), whether the Foxglove derivation
    reads it, whether it holds one of the last step's messages."""

    key: str
    once: bool
    derived: bool
    final: bool
    recent: dict[int, None] = dataclasses.field(default_factory=dict)


class Backlog:
    """The samples between Zenoh's callback and the writer, bounded in count and bytes: a put
    beyond waits (the subscriber's back-pressure); the writer takes all that are queued at
    once. It is woken at once only from WAKE_SAMPLES samples on, and otherwise looks every
    WAKE_S: a wake per sample was a thread switch per sample (formation-wedge: 21 a step, a
    batch of one each), and the file need not be written within microseconds. The writer's
    batch in hand is at most one backlog more."""

    def __init__(self, samples: int, nbytes: int) -> None:
        self._items: collections.deque[tuple[str, bytes, bool, int]] = collections.deque()
        self._samples, self._limit, self._bytes = samples, nbytes, 0
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item: tuple[str, bytes, bool, int]) -> None:
        """Queue one sample for the writer; blocks while the backlog is full.

        Args:
            item: (key, payload, a copy put again, log time in ns).
        """
        with self._cond:
            while not self._closed and (
                len(self._items) >= self._samples or self._bytes >= self._limit
            ):
                self._cond.notify_all()  # the writer, to make room
                self._cond.wait(0.1)  # bounded: the close is checked again
            self._items.append(item)
            self._bytes += len(item[1])
            if len(self._items) >= WAKE_SAMPLES:
                self._cond.notify_all()

    def take(self) -> list[tuple[str, bytes, bool, int]] | None:
        """Every sample queued, oldest first (waiting for one); None once closed and empty."""
        with self._cond:
            while not self._items:
                if self._closed:
                    return None
                self._cond.wait(WAKE_S)
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()  # a put waiting for room
            return items

    def close(self) -> None:
        """Take no more samples; the writer drains what is queued."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def record_until_stopped(recorder: Recorder, life: Lifetime) -> int:
    """Block until SIGTERM / SIGINT / parent death, then finish."""
    while not life.stop.wait(0.2):
        if life.done():
            break
    return recorder.finish()
