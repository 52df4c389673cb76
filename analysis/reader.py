"""Reading run.mcap back into numpy arrays indexed [step, agent, component].

One pass over the file (testudo.analysis.mcap_scan: a chunk at a time, never the whole file)
decodes each message as its type (testudo.logformat.names.message_type; null numbers read back
as NaN) and hands it to the run's running state (testudo.analysis.stream), which writes it into
arrays preallocated for the run's steps and keeps no object per message. The pass needs no
summary section, so a file cut short by a crash (kill -9 of the recorder) is read up to its
last complete chunk; the run is then trimmed to the steps for which every agent's state and
the proxy's record are present, and a warning says how much was salvaged. Channels follow
the MCAP contract of topics and are parsed with :func:`testudo.logformat.names.parse`, never
built here.

A window `read_run(path, steps=slice(a, b))` reads steps a..b-1 alone: in a finished file the
chunk indexes and testudo's per-chunk step index (testudo.analysis.mcap_index) take the reader
to the chunks that hold them, and nothing else is decompressed; a salvaged file is scanned.

This is testudo's one reader of run files: analysis, replay and the bench all read through
:func:`read_run` (the launcher's end-of-run summary reads the record's metadata only). Several
files of one run (segments run.mcap, run.001.mcap, ... written when the recorder rolls over
(`--segment-mib`) or is restarted, or the run's folder holding them) are read together, in
segment order (testudo.logformat.mcap_log.segment_files); every message carries its step, so a
step split across two segments is whole again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgspec

from testudo.agents.fate_table import FateTable, StepTable, TableBuilder
from testudo.analysis.mcap_index import FileIndex, file_index
from testudo.analysis.mcap_scan import McapScan, chunk_messages
from testudo.analysis.run_data import RunData as RunData
from testudo.analysis.run_data import pandas_module as pandas_module
from testudo.analysis.stream import RunStream
from testudo.logformat import names
from testudo.logformat.mcap_log import segment_files
from testudo.model.errors import ArgumentError, RunFileError, ScenarioError
from testudo.model.scenario import Scenario, parse_scenario


def run_files(paths: list[Path] | tuple[Path, ...]) -> list[Path]:
    """The files of one run: directories are expanded to their *.mcap segments, in order."""
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = segment_files(p)
            if not found:
                raise RunFileError(f"{p}: no .mcap files in this directory")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise RunFileError(f"{p}: no such file")
    if not files:
        raise RunFileError("no run file given")
    return files


MAX_PREALLOCATED = 10_000_000  # steps; a larger "steps" in the metadata is grown to instead


class _Read:
    """One read of a run's files: metadata, the stream of its messages, what went wrong."""

    def __init__(self, files: list[Path], window: tuple[int, int] | None) -> None:
        self.files, self.window = files, window
        self.label = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} more)"
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.run_ids: set[str] = set()
        self.other: dict[str, list[Any]] = {}
        self.tables: dict[str, TableBuilder] = {}  # agent/<i>/fate and /timing, as columns
        self.stream: RunStream | None = None
        self.pending: list[tuple[tuple, Any, int]] = []  # messages before the scenario
        self.messages = 0
        self.last_step = -1  # of any state or proxy record, in the window or not
        self.cut: list[str] = []
        self.chunks_read = 0
        self.count = 0  # messages decoded in the file being read
        self.top = 0  # the steps recorded at all (rows), complete or not

    def read(self, *, inboxes_below: int | None = None) -> None:
        """Every file in order; `inboxes_below`: the second pass, inboxes of rows below it only."""
        for path in self.files:
            index = file_index(path) if self.window is not None else None
            with McapScan(path, batch=True) as scan:
                if index is not None and index.steps is not None:
                    self._take_index(index)
                    kinds = {cid: self._kinds(topic) for cid, topic in index.channels.items()}
                    records = scan.chunk_records(index.chunks_of(*self.window))
                else:
                    kinds, records = {}, scan.records()
                self._file(path, scan, records, kinds, inboxes_below)
                self.chunks_read += scan.chunks_read

    def _take_index(self, index: FileIndex) -> None:
        for name, data in index.metadata:
            self.metadata.setdefault(name, data)
        for name, _media, data in index.attachments:
            self.attachments.setdefault(name, data)

    def _kinds(self, topic: str) -> tuple[tuple, msgspec.json.Decoder, msgspec.json.Decoder] | None:
        """(kind, its decoder of one message, its decoder of a JSON array of them)."""
        kind = _kind(topic, self.run_ids)
        return None if kind is None else (kind, *_decoders(topic))

    def _file(self, path: Path, scan: McapScan, records, kinds: dict, second: int | None) -> None:
        """The records of one file: a chunk's messages decoded a channel at a time."""
        self.count = 0
        for rec in records:
            tag = rec[0]
            if tag == "batch":
                if not self._batch(path, rec[1], rec[2], kinds, second):
                    break
            elif tag == "message":
                if not self._one(path, kinds.get(rec[1]), rec[3], rec[2], second):
                    break
            elif tag == "channel":
                kinds[rec[1]] = self._kinds(rec[2])
            elif tag == "attachment":
                self.attachments.setdefault(rec[1], rec[3])
            else:
                self.metadata.setdefault(rec[1], rec[2])
        if second is None:
            if scan.problem is not None:
                self.cut.append(scan.problem)
            self.messages += self.count

    def _batch(self, path: Path, groups: dict, inner, kinds: dict, second: int | None) -> bool:
        """One chunk's messages, {channel id: (log times, payloads)}: each channel's decoded
        with one call (a JSON array of its payloads). If one does not decode, the chunk is
        read message by message in file order instead, up to the unreadable one."""
        decoded = []
        for cid, (log_ns, payloads) in groups.items():
            found = kinds.get(cid)
            if found is None or (second is not None and found[0][0] != "inbox"):
                continue
            try:
                msgs = found[2].decode(b"[" + b",".join(payloads) + b"]")
            except msgspec.DecodeError:
                msgs = None
            if msgs is None or len(msgs) != len(payloads):
                return self._one_by_one(path, inner, kinds, second)
            decoded.append((found[0], msgs, log_ns))
        for kind, msgs, log_ns in decoded:
            self.count += len(msgs)
            if second is not None:
                for msg in msgs:
                    self.stream.inbox_of(kind[1], msg, limit=second)
            else:
                self._messages(kind, msgs, log_ns)
        return True

    def _one_by_one(self, path: Path, inner, kinds: dict, second: int | None) -> bool:
        """A chunk whose batch did not decode: its messages one at a time, in file order."""
        for cid, log_ns, payload in chunk_messages(inner):
            if not self._one(path, kinds.get(cid), payload, log_ns, second):
                return False
        return True

    def _one(self, path: Path, found, payload, log_ns: int, second: int | None) -> bool:
        """One message (False: it did not decode, and the file is read no further)."""
        if found is None:
            return True
        kind, dec = found[0], found[1]
        if second is not None and kind[0] != "inbox":
            return True
        try:
            msg = dec.decode(payload)
        except msgspec.DecodeError as exc:
            self.cut.append(f"{path}: unreadable message after {self.count} messages ({exc})")
            return False
        self.count += 1
        if second is not None:
            self.stream.inbox_of(kind[1], msg, limit=second)
        else:
            self._message(kind, msg, log_ns)
        return True

    def _messages(self, kind: tuple, msgs: list, log_ns: list[int]) -> None:
        """A channel's messages of one chunk, in order (as :meth:`_message` each)."""
        s = self.stream
        if kind[0] in ("fate", "timing"):
            self._table(kind, msgs)
        elif s is None or kind[0] == "other":
            for msg, t in zip(msgs, log_ns, strict=True):
                self._message(kind, msg, t)
        elif kind[0] == "state":
            self.last_step = max(self.last_step, max(m.step for m in msgs))
            s.states_of(kind[1], msgs)
        elif kind[0] == "packet":
            s.packets_of(kind[1], msgs)
        elif kind[0] == "inbox":
            for msg in msgs:
                s.inbox_of(kind[1], msg)
        else:
            self.last_step = max(self.last_step, max(m.step for m in msgs))
            for msg, t in zip(msgs, log_ns, strict=True):
                s.proxy_step(msg, t)

    def _message(self, kind: tuple, msg: Any, log_ns: int) -> None:
        if kind[0] in ("state", "step"):
            self.last_step = max(self.last_step, msg.step)
        if kind[0] in ("fate", "timing"):
            self._table(kind, [msg])
            return
        if kind[0] == "other":
            step = getattr(msg, "step", None)
            w = self.window
            if w is None or not isinstance(step, int) or w[0] <= step < w[1]:
                self.other.setdefault(kind[1], []).append(msg)
            return
        if self.stream is None and not self._start():
            self.pending.append((kind, msg, log_ns))
            return
        self._feed(kind, msg, log_ns)

    def _table(self, kind: tuple, msgs: list) -> None:
        """Fates or agent steps into their channel's columns (the window's steps alone)."""
        w = self.window
        if w is not None:
            msgs = [m for m in msgs if w[0] <= m.step < w[1]]
        if not msgs:  # a channel is first seen at its first message kept, as `other`'s are
            return
        b = self.tables.get(kind[1])
        if b is None:
            b = self.tables[kind[1]] = TableBuilder(FateTable if kind[0] == "fate" else StepTable)
        b.extend(msgs)

    def tables_of(self, kind: str) -> list:
        """The tables of every channel of `kind` ("fate" or "timing"), in the order first seen."""
        return [b.table() for key, b in self.tables.items() if key.endswith("/" + kind)]

    def _feed(self, kind: tuple, msg: Any, log_ns: int) -> None:
        s = self.stream
        if kind[0] == "state":
            s.state_of(kind[1], msg)
        elif kind[0] == "packet":
            s.packet_of(kind[1], msg)
        elif kind[0] == "inbox":
            s.inbox_of(kind[1], msg)
        else:
            s.proxy_step(msg, log_ns)

    def _start(self) -> bool:
        """Open the stream once the scenario is known (its metadata leads a testudo file)."""
        if "toml" not in self.metadata.get("scenario", {}):
            return False
        self.stream = RunStream(self.scenario(), self.capacity(), self.window)
        for item in self.pending:
            self._feed(*item)
        self.pending.clear()
        return True

    def info(self) -> dict[str, object]:
        return {k: _json_or_text(v) for k, v in self.metadata.get("run", {}).items()}

    def capacity(self) -> int:
        steps = self.info().get("steps")
        return steps if isinstance(steps, int) and 0 < steps <= MAX_PREALLOCATED else 1024

    def scenario(self) -> Scenario:
        try:
            return parse_scenario(
                self.metadata["scenario"]["toml"],
                f"{self.label} [scenario]",
                controller_source=_controller_source(self.metadata, self.attachments),
                realtime=_timing_mode(self.info()) == "realtime",  # a lockstep file, --realtime
                attacker_sources=_attacker_sources(self.metadata, self.attachments),
            )
        except ScenarioError as exc:
            raise RunFileError(f"recorded scenario is unusable: {exc}") from None


def read_run(
    paths: list[Path] | tuple[Path, ...] | Path | str, *, steps: slice | None = None
) -> RunData:
    """Read one run from a file, several segment files or a directory.

    Args:
        paths: run.mcap, several segment files of one run, or the folder holding them.
        steps: a window slice(a, b): steps a..b-1 alone, at rows 0..b-a-1 (`first_step` a).
            A finished file's chunk indexes take the reader to the chunks that hold them;
            a salvaged one is scanned from the start.

    Returns:
        The run's arrays (RunData). Raises RunFileError if the files are unusable, and
        ArgumentError for a window that is not within the record's steps.
    """
    if isinstance(paths, str | Path):
        paths = [Path(paths)]
    files = run_files(paths)
    label = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} more)"
    window = None if steps is None else _window(steps, files, label)
    r = _Read(files, window)
    r.read()
    if not r.run_ids:
        raise RunFileError(f"{r.label}: no testudo channels (an MCAP file from another tool?)")
    if "scenario" not in r.metadata or "toml" not in r.metadata["scenario"]:
        raise RunFileError(f"{r.label}: no scenario metadata: not a testudo run file")
    info = r.info()
    run_id = info.get("run_id")
    if not isinstance(run_id, str):
        if len(r.run_ids) > 1:
            raise RunFileError(f"{r.label}: several runs in these files: {sorted(r.run_ids)}")
        run_id = next(iter(r.run_ids))
    if r.stream is None:
        r._start()
    if window is not None:
        _check_window(window, r.last_step, r.label)
    return _assemble(r, run_id, info)


def recorded_steps(files: list[Path]) -> int | None:
    """The steps of a run's finished files by their step indexes (last step + 1), without
    reading a message; None when a file has no index (salvaged, or of another writer)."""
    last = -1
    for f in files:
        index = file_index(f)
        top = None if index is None else index.last_step()
        if top is None:
            return None
        last = max(last, top)
    return last + 1


def _has(label: object, steps: int | None) -> str:
    return f"{label} has steps 0:{steps}" if steps else f"{label} has no step index: salvaged?"


def _window(steps: slice, files: list[Path], label: object) -> tuple[int, int]:
    """(a, b) of a window slice(a, b); ArgumentError naming the record's steps if it is not
    one of whole steps, is empty or reversed, or is outside the record (by its index)."""
    a, b = steps.start, steps.stop
    have = recorded_steps(files)
    whole = all(isinstance(v, int) and not isinstance(v, bool) for v in (a, b))
    if steps.step not in (None, 1) or not whole:
        raise ArgumentError(f"steps: {_text(steps)} is not a window A:B of whole steps "
                            f"({_has(label, have)})")  # fmt: skip
    if a < 0 or b <= a:
        raise ArgumentError(f"steps: {a}:{b} is negative, empty or reversed (A:B, 0 <= A < B; "
                            f"{_has(label, have)})")  # fmt: skip
    if have is not None and b > have:
        _check_window((a, b), have - 1, label)
    return a, b


def _text(steps: slice) -> str:
    if steps.stop is None and isinstance(steps.start, str):
        return repr(steps.start)
    return f"{steps.start}:{steps.stop}" + ("" if steps.step is None else f":{steps.step}")


def _check_window(window: tuple[int, int], last: int, label: object) -> None:
    if last < 0 or window[1] > last + 1:
        raise ArgumentError(f"steps: {window[0]}:{window[1]} is outside the record "
                            f"({_has(label, last + 1 if last >= 0 else None)})")  # fmt: skip


def _assemble(r: _Read, run_id: str, info: dict) -> RunData:
    """The run's RunData: cut to its complete steps, with the warnings of what was missing."""
    T = _complete_steps(r, run_id)
    return RunData(
        paths=tuple(str(f) for f in r.files),
        run_id=run_id,
        scenario=r.stream.sc,
        run_info=info,
        messages=r.messages,
        complete=not r.cut,
        warnings=_warnings(r, info, T),
        other=r.other,
        fates=FateTable.concat(r.tables_of("fate")),
        agent_steps=StepTable.concat(r.tables_of("timing")),
        first_step=r.stream.lo,
        **r.stream.arrays(T),
    )


def _complete_steps(r: _Read, run_id: str) -> int:
    """T, the steps every agent's state and the proxy's record reached; the inboxes read
    again up to T when one of them was beyond (a salvaged or unfinished record)."""
    s = r.stream
    if not s.any_state:
        raise RunFileError(f"{r.files[0]}: no agent state channels for run {run_id!r}")
    T, r.top = s.complete_steps()
    if s.last_inbox >= T:  # an inbox beyond the complete steps: the inboxes again, up to T
        s.reset_inboxes()
        r.read(inboxes_below=T)
    if T == 0:
        raise RunFileError(
            f"{r.files[0]}: no complete step recorded (salvage found nothing usable)"
        )
    return T


def _warnings(r: _Read, info: dict, T: int) -> tuple[str, ...]:
    """What the read found wrong: cut files, a salvage, or a run stopped short of its steps."""
    warnings = list(r.cut)
    expected = info.get("steps") if r.window is None else None
    if r.top > T or r.cut:
        lo = 0 if r.window is None else r.window[0]
        warnings.append(
            f"salvaged {T} complete steps ({lo}..{lo + T - 1}) from {r.messages} messages"
            + (f" of a {expected}-step run" if isinstance(expected, int) else "")
        )
    elif isinstance(expected, int) and expected > T:
        warnings.append(f"the run stopped after {T} of {expected} steps")
    return tuple(warnings)


_DECODERS: dict[Any, tuple[msgspec.json.Decoder, msgspec.json.Decoder]] = {}


def _decoders(topic: str) -> tuple[msgspec.json.Decoder, msgspec.json.Decoder]:
    """The validating decoders of a topic's message type (untyped for a key of no stream):
    of one message, and of a list of them."""
    kind = names.message_type(topic)
    if kind not in _DECODERS:
        one = kind if kind is not None else Any
        _DECODERS[kind] = (msgspec.json.Decoder(one), msgspec.json.Decoder(list[one]))
    return _DECODERS[kind]


def _kind(topic: str, run_ids: set[str]) -> tuple | None:
    """("state", i), ("packet", i), ("inbox", i), ("step",), ("fate", key), ("timing", key)
    or ("other", key); None: foreign."""
    try:
        run_id, parts = names.parse(topic)
    except ValueError:
        return None
    run_ids.add(run_id)
    if len(parts) == 3 and parts[0] == "agent" and parts[2] in ("state", "packet", "inbox"):
        try:
            return (parts[2], int(parts[1]))
        except ValueError:
            return None
    if len(parts) == 3 and parts[0] == "agent" and parts[2] in ("fate", "timing"):
        return (parts[2], "/".join(parts))
    if topic == names.proxy_step(run_id):
        return ("step",)
    return ("other", "/".join(parts))


def _controller_source(metadata: dict, attachments: dict) -> str | None:
    """The recorded source of the run's controller file (testudo/logformat/mcap_log.py): the
    record is read without the folder it was run from."""
    name = metadata.get("controller", {}).get("source", "")
    data = attachments.get(name) if name else None
    return None if data is None else data.decode()


def _timing_mode(info: dict) -> str | None:
    timing = info.get("timing")
    return timing.get("mode") if isinstance(timing, dict) else None


def _attacker_sources(metadata: dict, attachments: dict) -> dict[str, str]:
    """The recorded sources of the run's plug-in attackers, by reference."""
    out = {}
    for key, meta in metadata.items():
        data = attachments.get(meta.get("source", "")) if key.startswith("attacker/") else None
        if data is not None:
            out[meta["ref"]] = data.decode()
    return out


def _json_or_text(v: str) -> object:
    try:
        return json.loads(v)
    except ValueError:
        return v
