"""The reader as it was before it streamed, kept as the reference that the streamed reader must
equal bit for bit (tests/test_stream_reader.py and the record check in conftest.py).

It reads each whole file into memory and keeps one Python object per message; only its
RunData is the library's own, so that the two results compare field by field. A real-time
record's fates and agent steps stay objects here (`legacy_fates`), and the streamed reader's
columns (RunData.fates, .agent_steps) must give them back one for one.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lz4.frame
import msgspec
import numpy as np
import pytest
import zstandard

from testudo.agents.fate_table import FateTable, StepTable
from testudo.analysis.reader import RunData as _RunData
from testudo.analysis.reader import read_run, run_files
from testudo.api.analyze import analyze
from testudo.logformat import names
from testudo.model.errors import RunFileError, ScenarioError
from testudo.model.messages import vector
from testudo.model.scenario import Scenario, parse_scenario

MAGIC = b"\x89MCAP0\r\n"
_CHANNEL, _MESSAGE, _CHUNK, _METADATA, _DATA_END, _FOOTER = 0x04, 0x05, 0x06, 0x0C, 0x0F, 0x02
_ATTACHMENT = 0x09
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


def _string_map(buf, pos: int) -> dict[str, str]:
    (size,) = _U32.unpack_from(buf, pos)
    pos, end, out = pos + 4, pos + 4 + size, {}
    while pos < end:
        k, pos = _string(buf, pos)
        out[k], pos = _string(buf, pos)
    return out


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


class McapScan:
    """The records of one MCAP file, in file order.

    Iterate :meth:`records` for ("channel", id, topic), ("message", channel id, log time ns,
    payload), ("metadata", name, {key: value}) and ("attachment", name, media type, data)
    tuples. Afterwards `complete` says whether
    the data section ended properly and `problem` why not (cut short or a corrupt record).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._data = self.path.read_bytes()
        except OSError as exc:
            raise RunFileError(f"{self.path}: cannot read: {exc.strerror}") from None
        if len(self._data) < len(MAGIC):
            raise RunFileError(f"{self.path}: empty or not an MCAP file ({len(self._data)} bytes)")
        if self._data[: len(MAGIC)] != MAGIC:
            raise RunFileError(f"{self.path}: not an MCAP file")
        self.complete = False
        self.problem: str | None = None
        self.messages = 0

    def records(self) -> Iterator[tuple]:
        try:
            self.complete = yield from self._records(memoryview(self._data), len(MAGIC), True)
        except Exception as exc:  # a corrupt record: keep what came before it
            self.problem = f"{self.path}: unreadable record after {self.messages} messages ({exc})"
            return
        if not self.complete:
            self.problem = f"{self.path}: cut short after {self.messages} messages"

    def _records(self, buf: memoryview, pos: int, top: bool) -> Iterator[tuple]:
        """Records from `pos`; returns True when the data section ended (DataEnd / Footer)."""
        end = len(buf)
        while pos + 9 <= end:
            op = buf[pos]
            (length,) = _U64.unpack_from(buf, pos + 1)
            body, pos = pos + 9, pos + 9 + length
            if pos > end:
                return False  # this record was cut off: everything before it is kept
            if op == _MESSAGE:
                self.messages += 1
                (cid,) = _U16.unpack_from(buf, body)
                yield ("message", cid, _U64.unpack_from(buf, body + 6)[0], buf[body + 22 : pos])
            elif op == _CHUNK:
                (size,) = _U64.unpack_from(buf, body + 16)
                compression, p = _string(buf, body + 28)
                (n,) = _U64.unpack_from(buf, p)
                inner = _decompress(compression, buf[p + 8 : p + 8 + n], size)
                yield from self._records(memoryview(inner), 0, False)
            elif op == _CHANNEL:
                (cid,) = _U16.unpack_from(buf, body)
                yield ("channel", cid, _string(buf, body + 4)[0])
            elif op == _METADATA:
                name, p = _string(buf, body)
                yield ("metadata", name, _string_map(buf, p))
            elif op == _ATTACHMENT:  # log time, create time, name, media type, data, crc
                name, p = _string(buf, body + 16)
                media, p = _string(buf, p)
                (n,) = _U64.unpack_from(buf, p)
                yield ("attachment", name, media, bytes(buf[p + 8 : p + 8 + n]))
            elif top and op in (_DATA_END, _FOOTER):
                return True
        return not top


class _Raw:
    """Decoded messages of one or more files, before they become arrays."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.run_ids: set[str] = set()
        self.by_kind: dict[tuple, list[Any]] = defaultdict(list)
        self.step_log_ns: dict[int, int] = {}  # proxy/step: step -> log time
        self.messages = 0
        self.cut: list[str] = []


def _read_file(path: Path, raw: _Raw) -> None:
    """Every testudo message of `path`, decoded as its type (testudo.analysis.mcap_scan)."""
    scan = McapScan(path)
    kinds: dict[int, tuple[tuple, msgspec.json.Decoder] | None] = {}
    count = 0
    for rec in scan.records():
        if rec[0] == "message":
            found = kinds.get(rec[1])
            if found is None:
                continue
            kind, dec = found
            try:
                msg = dec.decode(rec[3])
            except msgspec.DecodeError as exc:
                raw.cut.append(f"{path}: unreadable message after {count} messages ({exc})")
                break
            raw.by_kind[kind].append(msg)
            if kind == ("step",):
                raw.step_log_ns[msg.step] = rec[2]
            count += 1
        elif rec[0] == "channel":
            kind = _kind(rec[2], raw)
            kinds[rec[1]] = None if kind is None else (kind, _decoder(rec[2]))
        elif rec[0] == "attachment":
            raw.attachments.setdefault(rec[1], rec[3])
        else:
            raw.metadata.setdefault(rec[1], rec[2])
    if scan.problem is not None:
        raw.cut.append(scan.problem)
    raw.messages += count


_DECODERS: dict[Any, msgspec.json.Decoder] = {}


def _decoder(topic: str) -> msgspec.json.Decoder:
    """The validating decoder of a topic's message type (untyped for a key of no stream)."""
    kind = names.message_type(topic)
    if kind not in _DECODERS:
        _DECODERS[kind] = msgspec.json.Decoder(kind if kind is not None else Any)
    return _DECODERS[kind]


def _kind(topic: str, raw: _Raw) -> tuple | None:
    """("state", i), ("packet", i), ("inbox", i), ("step",) or ("other", topic); None: foreign."""
    try:
        run_id, parts = names.parse(topic)
    except ValueError:
        return None
    raw.run_ids.add(run_id)
    if len(parts) == 3 and parts[0] == "agent" and parts[2] in ("state", "packet", "inbox"):
        try:
            return (parts[2], int(parts[1]))
        except ValueError:
            return None
    if topic == names.proxy_step(run_id):
        return ("step",)
    return ("other", "/".join(parts))


def legacy_read_run(paths: list[Path] | tuple[Path, ...] | Path | str) -> _RunData:
    """Read one run from a file, several segment files or a directory; RunFileError if unusable."""
    if isinstance(paths, str | Path):
        paths = [Path(paths)]
    files = run_files(paths)
    raw = _Raw()
    for f in files:
        _read_file(f, raw)
    label = files[0] if len(files) == 1 else f"{files[0]} (+{len(files) - 1} more)"
    if not raw.run_ids:
        raise RunFileError(f"{label}: no testudo channels (an MCAP file from another tool?)")
    if "scenario" not in raw.metadata or "toml" not in raw.metadata["scenario"]:
        raise RunFileError(f"{label}: no scenario metadata: not a testudo run file")
    info = {k: _json_or_text(v) for k, v in raw.metadata.get("run", {}).items()}
    run_id = info.get("run_id")
    if not isinstance(run_id, str):
        if len(raw.run_ids) > 1:
            raise RunFileError(f"{label}: several runs in these files: {sorted(raw.run_ids)}")
        run_id = next(iter(raw.run_ids))
    try:
        scenario = parse_scenario(
            raw.metadata["scenario"]["toml"],
            f"{label} [scenario]",
            controller_source=_controller_source(raw),
            realtime=(info.get("timing") or {}).get("mode") == "realtime",
            attacker_sources={
                meta["ref"]: raw.attachments[meta["source"]].decode()
                for key, meta in raw.metadata.items()
                if key.startswith("attacker/") and meta.get("source", "") in raw.attachments
            },
        )
    except ScenarioError as exc:
        raise RunFileError(f"recorded scenario is unusable: {exc}") from None
    return _assemble(files, run_id, scenario, info, raw)


def _controller_source(raw: _Raw) -> str | None:
    """The recorded source of the run's controller file (testudo/logformat/mcap_log.py): the
    record is read without the folder it was run from."""
    name = raw.metadata.get("controller", {}).get("source", "")
    data = raw.attachments.get(name) if name else None
    return None if data is None else data.decode()


def _json_or_text(v: str) -> object:
    try:
        return json.loads(v)
    except ValueError:
        return v


def _assemble(files, run_id: str, sc: Scenario, info: dict, raw: _Raw) -> _RunData:
    A, n, m = len(sc.agents), sc.dynamics.n, sc.dynamics.m
    states = [raw.by_kind.get(("state", i), []) for i in range(A)]
    steps_msgs = raw.by_kind.get(("step",), [])
    if not any(states):
        raise RunFileError(f"{files[0]}: no agent state channels for run {run_id!r}")
    top = max([o.step for s in states for o in s] + [o.step for o in steps_msgs]) + 1
    have = np.zeros((top, A + 1), dtype=bool)  # column A: proxy/step
    x = np.full((top, A, n), np.nan)
    z, x_hat = np.full_like(x, np.nan), np.full_like(x, np.nan)
    u = np.full((top, A, m), np.nan)
    verdicts = []
    for i, objs in enumerate(states):
        if not objs:
            continue
        verdicts.extend((i, v.sender, v.step, v.age, v.statistic, v.accepted)
                        for o in objs for v in o.verdicts)  # fmt: skip
        k = np.fromiter((o.step for o in objs), int, len(objs))
        have[k, i] = True
        x[k, i] = vector([o.x for o in objs])
        z[k, i] = vector([o.z for o in objs])
        x_hat[k, i] = vector([o.x_hat for o in objs])
        u[k, i] = vector([o.u for o in objs])
    attacked = np.zeros((top, A), dtype=bool)
    counts = np.zeros((top, 4), dtype=int)
    hits: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
    clipped: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
    for o in steps_msgs:
        k = o.step
        have[k, A] = True
        attacked[k, o.attacked] = True
        counts[k] = (o.sent, o.dropped, o.delivered, o.in_flight)
        for name, units in o.hits.items():
            hits.setdefault(name, []).extend((k, tuple(u)) for u in units)
        for name, units in o.clipped.items():
            clipped.setdefault(name, []).extend((k, tuple(u)) for u in units)
    missing = np.flatnonzero(~have.all(axis=1))
    T = int(missing[0]) if missing.size else top
    warnings = list(raw.cut)
    expected = info.get("steps")
    if top > T or raw.cut:
        warnings.append(
            f"salvaged {T} complete steps (0..{T - 1}) from {raw.messages} messages"
            + (f" of a {expected}-step run" if isinstance(expected, int) else "")
        )
    elif isinstance(expected, int) and expected > T:
        warnings.append(f"the run stopped after {T} of {expected} steps")
    if T == 0:
        raise RunFileError(f"{files[0]}: no complete step recorded (salvage found nothing usable)")
    edge_index = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    fate = np.full((T, len(sc.edges)), -1, dtype=np.int8)
    delay = np.full((T, len(sc.edges)), -1, dtype=np.int16)
    drops = []
    deceived = []
    for r in range(1, A):
        for o in raw.by_kind.get(("inbox", r), []):
            k = o.step
            if k >= T:
                continue
            deceived.extend((r, d.sender, d.step, tuple(d.attacks), d.source) for d in o.deceived)
            for d in o.delayed:  # in flight until an inbox says otherwise
                fate[k, edge_index[(d.sender, r)]] = 2
            for p in o.packets:
                e = edge_index[(p.sender, r)]
                fate[p.step, e], delay[p.step, e] = 1, k - p.step
            if o.drops:
                for d in o.drops:
                    e = edge_index[(d.sender, r)]
                    fate[d.step, e] = 0
                    drops.append((d.step, e, k, tuple(d.by)))
            else:  # a record of before the fault models: the dropped packets are of step k
                for s in o.dropped:
                    fate[k, edge_index[(s, r)]] = 0
                    drops.append((k, edge_index[(s, r)], k, ()))
    pk_x = np.full((T, A, n), np.nan)
    pk_u = np.full((T, A, m), np.nan)
    sent_by = np.zeros(A, dtype=int)
    for i in range(A):
        objs = [o for o in raw.by_kind.get(("packet", i), []) if o.step < T]
        sent_by[i] = len(objs)
        if objs:
            k = np.fromiter((o.step for o in objs), int, len(objs))
            pk_x[k, i] = vector([o.x_hat for o in objs])
            pk_u[k, i] = vector([o.u_prev for o in objs])
    other = {k[1]: v for k, v in raw.by_kind.items() if k[0] == "other"}
    fates, agent_steps = legacy_fates(other)
    other = {k: v for k, v in other.items() if not _timing_key(k)}
    log_ns = np.zeros(T, dtype=np.int64)
    for k, t in raw.step_log_ns.items():
        if k < T:
            log_ns[k] = t
    return _RunData(
        paths=tuple(str(f) for f in files),
        run_id=run_id,
        scenario=sc,
        run_info=info,
        steps=T,
        x=x[:T],
        z=z[:T],
        x_hat=x_hat[:T],
        u=u[:T],
        attacked=attacked[:T],
        sent=counts[:T, 0],
        dropped=counts[:T, 1],
        delivered=counts[:T, 2],
        fate=fate,
        delay=delay,
        drops=tuple(sorted(drops)),
        in_flight=counts[:T, 3],
        model_hits={n: sorted(h for h in v if h[0] < T) for n, v in hits.items()},
        packet_x_hat=pk_x,
        packet_u_prev=pk_u,
        packets_sent=sent_by,
        step_log_ns=log_ns,
        messages=raw.messages,
        complete=not raw.cut,
        warnings=tuple(warnings),
        other=other,
        fates=FateTable.of(fates),
        agent_steps=StepTable.of(agent_steps),
        deceived=tuple(sorted(deceived)),
        verdicts=tuple(sorted(v for v in verdicts if v[2] < T)),
        model_clipped={n: sorted(h for h in v if h[0] < T) for n, v in clipped.items()},
    )


def _timing_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) == 3 and parts[0] == "agent" and parts[2] in ("fate", "timing")


def legacy_fates(other: dict[str, list]) -> tuple[list, list]:
    """The fates and agent steps of `other` as objects, channel by channel in its order (as
    testudo.analysis.timing.fates_of gathered them before they were columns)."""
    fates, steps = [], []
    for key, msgs in other.items():
        if _timing_key(key):
            (fates if key.endswith("/fate") else steps).extend(msgs)
    return fates, steps


def _by_channel(msgs) -> dict[int, list]:
    """Fates by receiver, agent steps by agent (their channels), each in record order."""
    out: dict[int, list] = {}
    for m in msgs:
        out.setdefault(getattr(m, "receiver", getattr(m, "agent", None)), []).append(
            msgspec.to_builtins(m)
        )
    return out


def assert_reads_alike(paths, *, analysis: bool = True) -> None:
    """The streamed reader (testudo.analysis.reader.read_run) equals this one on `paths`: the
    same error, or every array equal (NaN where NaN), every other field equal, and (with
    `analysis`) the same analysis (to_dict())."""
    try:
        want = legacy_read_run(paths)
    except Exception as exc:
        with pytest.raises(type(exc)) as got:
            read_run(paths)
        assert str(got.value) == str(exc)
        return
    got = read_run(paths)
    for field in dataclasses.fields(want):
        a, b = getattr(got, field.name), getattr(want, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, field.name
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        elif field.name == "scenario":
            assert a.text == b.text
        elif field.name in ("fates", "agent_steps"):
            assert _by_channel(a) == _by_channel(b), field.name
        elif field.name == "other":
            assert {k: [msgspec.to_builtins(m) for m in v] for k, v in a.items()} == {
                k: [msgspec.to_builtins(m) for m in v] for k, v in b.items()
            }
        else:
            assert a == b, field.name
    if analysis:
        assert analyze(got).to_dict() == analyze(want).to_dict()


def legacy_fate_messages(paths) -> tuple[list, list]:
    """A record's fates and agent steps as one object per message (read as this reader reads
    every message), for the object-based reference computations (tests/legacy_timing.py)."""
    raw = _Raw()
    for f in run_files([Path(paths)] if isinstance(paths, str | Path) else paths):
        _read_file(f, raw)
    return legacy_fates({k[1]: v for k, v in raw.by_kind.items() if k[0] == "other"})
