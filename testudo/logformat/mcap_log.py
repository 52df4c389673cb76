"""Writing run.mcap: one channel per key, json messages with jsonschema schemas.

Each channel's schema comes from its message type (testudo.logformat.names.message_type and
testudo.model.messages.json_schema).

The scenario's TOML text goes in as metadata ("scenario"), with the run's facts ("run"); a
scenario's own [protocol] controller is named with its params in metadata "controller", and
its source file is stored as an attachment ("controller/<file name>", text/x-python), so that
the record can be analysed and the run reproduced without the original folder.
Chunks are small and every chunk is flushed, so a writer killed with -9 loses little: the
non-seeking reader salvages everything up to the last complete chunk (see analysis/).

The writer keeps one chunk index (with its per-channel message index offsets) per chunk in
memory until the file is finished: ~1.4 KB per 32 KiB chunk, 11.6 MiB for 100,000 steps of a
4-agent run (docs/faults-and-security.md). For longer runs `segment_bytes` rolls to a new
file, run.mcap -> run.001.mcap -> run.002.mcap ..., each finished and whole (summary,
scenario and run metadata of its own), so that the memory stays bounded and each segment
opens alone in Foxglove; testudo.analysis reads a run's folder as one run.

Each file also says which steps each of its chunks holds (metadata STEPS_METADATA, key
"chunks": a JSON list of [first, last] step per chunk in file order, [-1, -1] for a chunk
with no message of a step; a message's step is its leading `{"step":k` field, as every
per-step message of testudo.model.messages is encoded). A reader of a window of steps seeks
to those chunks alone (testudo.analysis.mcap_index). It costs 16 bytes a chunk while writing.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import itertools
import json
import re
import struct
import tempfile
import zlib
from array import array
from pathlib import Path
from typing import Any, BinaryIO

import zstandard
from mcap.records import MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from testudo.logformat.foxglove import derived_schema
from testudo.logformat.names import message_type
from testudo.logformat.tally import TALLY_METADATA, RecordTally
from testudo.model.attacker import PluginAttack
from testudo.model.controller import ControllerSpec
from testudo.model.messages import json_schema

CHUNK_SIZE = 32 * 1024
# A Message record: opcode 0x05, its length, then channel id, sequence, log and publish time.
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 22  # the bytes of the record after its length, before the data
# A zstd Chunk record up to its data: opcode 0x06, length, start and end time, uncompressed
# size and CRC, the compression's name ("zstd", length first), the data's length.
_CHUNK = struct.Struct("<BQQQQII4sQ")
_CHUNK_FIELDS = _CHUNK.size - 9
# A ChunkIndex record (opcode 0x08): up to its message index offsets (channel id, offset),
# and after them (message index length, "zstd", compressed and uncompressed size).
_CHUNK_INDEX = struct.Struct("<BQQQQQI")
_CHUNK_INDEX_FIELDS = _CHUNK_INDEX.size - 9
_OFFSET = struct.Struct("<HQ")
_CHUNK_INDEX_TAIL = struct.Struct("<QI4sQQ")
# A MessageIndex record up to its entries: opcode 0x07, length, channel id, entries' bytes.
_INDEX = struct.Struct("<BQHI")
GENERIC_SCHEMA = {"title": "testudo.Message", "type": "object"}
_SEGMENT = re.compile(r"\.(\d+)\.mcap$")
CONTROLLER_MEDIA_TYPE = "text/x-python"
STEPS_METADATA = "chunk_steps"
_STEP = re.compile(rb'\{"step":(-?[0-9]+)[,}]')


def controller_metadata(spec: ControllerSpec) -> dict[str, str]:
    """The "controller" metadata record: reference, class, params (JSON), attachment name."""
    return {
        "ref": spec.ref,
        "class": spec.name,
        "params": json.dumps(spec.plain_params),
        "source": controller_attachment(spec) if spec.source else "",
    }


def controller_attachment(spec: ControllerSpec) -> str:
    """The attachment name of a scenario's controller source, "controller/<file name>".

    Args:
        spec: the scenario's [protocol] controller.
    """
    return f"controller/{spec.source_name}"


def attacker_metadata(p: PluginAttack) -> dict[str, str]:
    """The "attacker/<model>" metadata record of a plug-in attacker: reference, class, params
    (JSON), what it sees, its enforced bounds, its source's attachment name and SHA-256."""
    spec = p.spec
    return {
        "ref": spec.ref,
        "class": spec.name,
        "params": json.dumps(spec.plain_params),
        "sees": p.sees,
        "omniscient": json.dumps(p.omniscient),
        "max_burst": json.dumps(p.max_burst),
        "budget": json.dumps(None if p.kappa is None else {"kappa": p.kappa, "T": p.T}),
        "source": attacker_attachment(p) if spec.source else "",
        "sha256": hashlib.sha256(spec.source.encode()).hexdigest() if spec.source else "",
    }


def attacker_attachment(p: PluginAttack) -> str:
    """The name of the attachment that holds a plug-in attacker's source,
    "attacker/<model>/<file>"."""
    return f"attacker/{p.name}/{p.spec.source_name}"


def segment_key(path: Path) -> tuple[str, int]:
    """(stem, index) of a segment file: run.mcap -> ("run", 0), run.012.mcap -> ("run", 12)."""
    m = _SEGMENT.search(path.name)
    return (
        path.name[: m.start()] if m else path.name.removesuffix(".mcap"),
        int(m.group(1)) if m else 0,
    )


def segment_files(folder: Path) -> list[Path]:
    """The *.mcap files of a run's folder in segment order (run.mcap, run.001.mcap, ...)."""
    return sorted(Path(folder).glob("*.mcap"), key=segment_key)


def next_segment(path: Path) -> Path:
    """The segment after `path` and after every segment of its stem already on disk."""
    path = Path(path)
    stem, index = segment_key(path)
    taken = [
        segment_key(p)[1]
        for p in path.parent.glob(f"{glob.escape(stem)}*.mcap")
        if segment_key(p)[0] == stem
    ]
    return path.with_name(f"{stem}.{max([index, *taken]) + 1:03d}.mcap")


def schema_for(key: str) -> tuple[str, dict]:
    """(schema name, JSON schema) of the messages on `key`.

    Args:
        key: a run's key (names.name); a derived topic's schema is Foxglove's
            (testudo/logformat/foxglove.py).
    """
    derived = derived_schema(key)
    if derived is not None:
        return derived
    kind = message_type(key)
    return ("testudo.Message", GENERIC_SCHEMA) if kind is None else _typed_schema(kind)


@functools.cache
def _typed_schema(kind: Any) -> tuple[str, dict]:
    # once per type, shared: N = 1000 opens ~3,000 channels of a few types (msgspec's schema
    # generation was 8 % of a recorder's time)
    schema = json_schema(kind)
    return schema.get("title", "testudo.Message"), schema


class _FlushingFile:
    """A file wrapper that flushes to the OS after every write: a kill -9 keeps the bytes."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f

    def write(self, data: bytes) -> int:
        n = self._f.write(data)
        self._f.flush()
        return n

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()


class _SpilledIndexes:
    """The chunk indexes of a file being written, on disk until its summary is written.

    mcap's Writer keeps a ChunkIndex object per chunk (with a dict of its channels' message
    index offsets) until finish(): ~2 KB a chunk, the recorder's one growth in a long run
    (0.3 KiB a step for formation-wedge). Here each index is packed into its record's bytes
    as it is made and appended to an unnamed temporary file beside the record; the writer's
    list holds one small placeholder per run of consecutive chunks (mcap's own ChunkIndex
    objects, for a chunk its writer finishes itself, keep their place between them), whose
    write() copies the bytes back into the summary. The file is byte for byte the same.
    """

    def __init__(self, folder: Path) -> None:
        self._file = tempfile.TemporaryFile(dir=folder)  # noqa: SIM115 - closed in close()
        self._end = 0

    def add(self, indices: list, record: bytes) -> None:
        """Append one chunk's ChunkIndex record; `indices`: mcap's writer's list."""
        self._file.write(record)
        last = indices[-1] if indices else None
        if isinstance(last, _SpilledRun) and last.end == self._end:
            last.end += len(record)
        else:
            indices.append(_SpilledRun(self, self._end, self._end + len(record)))
        self._end += len(record)

    def read(self, start: int, end: int) -> bytes:
        self._file.seek(start)
        data = self._file.read(end - start)
        self._file.seek(0, 2)
        return data

    def close(self) -> None:
        self._file.close()


class _SpilledRun:
    """Consecutive chunk index records in the spill file, in mcap's writer's list."""

    __slots__ = ("end", "spill", "start")

    def __init__(self, spill: _SpilledIndexes, start: int, end: int) -> None:
        self.spill, self.start, self.end = spill, start, end

    def write(self, stream: Any) -> None:
        stream.write(self.spill.read(self.start, self.end))


class McapLog:
    """An MCAP file being written; `write` takes the raw payload of one message."""

    def __init__(
        self,
        path: str | Path,
        *,
        scenario_text: str,
        run_info: dict[str, object],
        controller: ControllerSpec | None = None,
        attackers: tuple[PluginAttack, ...] = (),
        chunk_size: int = CHUNK_SIZE,
        segment_bytes: int = 0,
        tally: RecordTally | None = None,
    ) -> None:
        """`tally`: counts every message written (testudo.logformat.tally), put into the last
        segment's metadata when the log is closed."""
        if segment_bytes < 0:
            raise ValueError(f"segment_bytes must be 0 (off) or positive, got {segment_bytes}")
        self.path = Path(path)
        self.paths = [self.path]  # every segment written, in order
        self._scenario_text = scenario_text
        self._run_info = {k: json.dumps(v) for k, v in run_info.items()}
        self._controller = controller
        self._attackers = attackers
        self._chunk_size = chunk_size
        self._segment_bytes = segment_bytes
        self.tally = tally
        self._seq = 0
        self.count = 0
        self._closed = False
        self._open(self.path)

    def _open(self, path: Path) -> None:
        self._file = _FlushingFile(open(path, "wb"))  # noqa: SIM115 - closed in close()
        # The full summary: chunk and message indexes, statistics. The reference TypeScript
        # reader (@mcap/core, used by Foxglove and Lichtblick) refuses chunk indexes that come
        # without message indexes, and Lichtblick then loads the whole file into memory.
        # CRCs of each chunk and of the data section: CRC-checking readers verify both.
        self._writer = Writer(
            self._file,
            chunk_size=self._chunk_size,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
            use_statistics=True,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="testudo", library="testudo")
        self._writer.add_metadata("scenario", {"toml": self._scenario_text})
        self._writer.add_metadata("run", self._run_info)
        spec = self._controller
        if spec is not None:
            self._writer.add_metadata("controller", controller_metadata(spec))
            if spec.source:
                self._writer.add_attachment(
                    create_time=0,
                    log_time=0,
                    name=controller_attachment(spec),
                    media_type=CONTROLLER_MEDIA_TYPE,
                    data=spec.source.encode(),
                )
        for p in self._attackers:
            self._writer.add_metadata(f"attacker/{p.name}", attacker_metadata(p))
            if p.spec.source:
                self._writer.add_attachment(
                    create_time=0,
                    log_time=0,
                    name=attacker_attachment(p),
                    media_type=CONTROLLER_MEDIA_TYPE,
                    data=p.spec.source.encode(),
                )
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._spill = _SpilledIndexes(path.parent)
        self._chunk_steps = array("q")  # first, last step of each chunk written
        self._first, self._last = -1, -1  # of the chunk being filled (-1: no step yet)
        # mcap's Writer.add_message builds a record object and packs it field by field: 12-17
        # us a message here, most of the recorder's time at N = 1000 (3,000 messages a step).
        # write() packs the record in one go into the same chunk, with the same statistics
        # and message index entries (tests/test_mcap_log.py: the file is byte for byte the
        # one add_message writes); with a writer whose internals differ it falls back.
        # Its chunks are finalised here too (_finalize_chunk: the same bytes, the message
        # indexes packed in one go rather than record by record).
        w = self._writer
        try:
            self._stats = w._Writer__statistics
            self._chunk = w._Writer__chunk_builder
            self._flush = w._Writer__flush
            self._stream = w._Writer__stream
            self._records = w._Writer__record_builder
            self._chunk_indices = w._Writer__chunk_indices
            self._chunk.record_writer._buffer.tell()
        except AttributeError:
            self._chunk = None

    def _finalize_chunk(self) -> None:
        """What mcap's Writer.__finalize_chunk writes for this writer (zstd, message indexes,
        CRCs), byte for byte, in one write: the chunk, then one MessageIndex per channel in it.
        Packing each index record by record was a fifth of the recorder's time at N = 100."""
        cb = self._chunk
        if cb.num_messages == 0:
            return
        self._stats.chunk_count += 1
        data = cb.end()
        packed = zstandard.compress(data)
        self._flush()  # whatever the writer had buffered goes first, as in mcap
        start = self._stream.tell()
        t0, t1 = cb.message_start_time, cb.message_end_time
        head = _CHUNK.pack(
            0x06,
            _CHUNK_FIELDS + len(packed),
            t0,
            t1,
            len(data),
            zlib.crc32(data),
            4,
            b"zstd",
            len(packed),
        )
        parts = [head, packed]
        index_start = start + len(head) + len(packed)
        offsets: dict[int, int] = {}
        pos = 0
        for cid, index in cb.message_indices.items():
            n = len(index.records)
            offsets[cid] = index_start + pos
            parts.append(_INDEX.pack(0x07, 6 + 16 * n, cid, 16 * n))
            parts.append(struct.pack(f"<{2 * n}Q", *itertools.chain.from_iterable(index.records)))
            pos += _INDEX.size + 16 * n
        self._records.write(b"".join(parts))
        self._flush()
        self._spill.add(self._chunk_indices, _CHUNK_INDEX.pack(
            0x08, _CHUNK_INDEX_FIELDS + 10 * len(offsets) + _CHUNK_INDEX_TAIL.size, t0, t1, start,
            len(head) + len(packed), 10 * len(offsets),
        ) + b"".join(_OFFSET.pack(c, o) for c, o in offsets.items())
          + _CHUNK_INDEX_TAIL.pack(pos, 4, b"zstd", len(packed), len(data)))  # fmt: skip
        cb.reset()
        self._sync_steps()

    def _sync_steps(self) -> None:
        """One (first, last) step per chunk finished: by us or by mcap's writer itself (it
        finishes a chunk that a new channel's record made too big)."""
        while len(self._chunk_steps) < 2 * self._stats.chunk_count:
            self._chunk_steps.extend((self._first, self._last))
            self._first = self._last = -1

    def _roll(self) -> None:
        """Finish this segment and go on in the next (its own schemas, channels, metadata)."""
        self._finish()
        self._file.close()
        self.path = next_segment(self.path)
        self.paths.append(self.path)
        self._open(self.path)

    def channel(self, key: str) -> int:
        """The channel id of `key`, registered (with its schema) on first use.

        Args:
            key: a run's key (names.name), the channel's topic.
        """
        cid = self._channels.get(key)
        if cid is None:
            title, schema = schema_for(key)
            sid = self._schemas.get(title)
            if sid is None:
                sid = self._writer.register_schema(
                    name=title, encoding="jsonschema", data=json.dumps(schema).encode()
                )
                self._schemas[title] = sid
            cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid)
            self._channels[key] = cid
            if self._chunk is not None:
                self._sync_steps()
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None):
        """Write one message.

        Args:
            key: its key, the channel's topic.
            payload: the message's JSON bytes.
            log_time_ns: when it was received, in ns since the epoch.
            publish_time_ns: when it was sent; the log time when not given.
        """
        cid = self.channel(key)
        t = log_time_ns
        pt = t if publish_time_ns is None else publish_time_ns
        cb = self._chunk
        if cb is None:
            self._writer.add_message(
                channel_id=cid, log_time=t, publish_time=pt, data=payload, sequence=self._seq
            )
        else:  # what Writer.add_message and ChunkBuilder.add_message do, in fewer steps
            st = self._stats
            if st.message_count == 0 or t < st.message_start_time:
                st.message_start_time = t
            if t > st.message_end_time:
                st.message_end_time = t
            st.channel_message_counts[cid] += 1
            st.message_count += 1
            if cb.num_messages == 0 or t < cb.message_start_time:
                cb.message_start_time = t
            if t > cb.message_end_time:
                cb.message_end_time = t
            index = cb.message_indices.get(cid)
            if index is None:
                index = cb.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
            buf = cb.record_writer._buffer
            index.records.append((t, buf.tell()))
            cb.num_messages += 1
            buf.write(_MESSAGE.pack(0x05, _MESSAGE_FIELDS + len(payload), cid, self._seq, t, pt))
            buf.write(payload)
            m = _STEP.match(payload)
            if m is not None:
                k = int(m.group(1))
                if self._first < 0 or k < self._first:
                    self._first = k
                self._last = max(self._last, k)
            if buf.tell() > self._chunk_size:
                self._finalize_chunk()
        self._seq += 1
        self.count += 1
        if self.tally is not None:
            self.tally.feed(key, payload)
        if self._segment_bytes and self._file.tell() >= self._segment_bytes:
            self._roll()

    def _finish(self) -> None:
        try:
            self._finish_file()
        finally:
            self._spill.close()

    def _finish_file(self) -> None:
        if self._chunk is not None:
            self._finalize_chunk()  # the last chunk too: mcap's finish then finds it empty
            steps = self._chunk_steps
            if any(k >= 0 for k in steps):
                pairs = [steps[j : j + 2].tolist() for j in range(0, len(steps), 2)]
                self._writer.add_metadata(STEPS_METADATA, {"chunks": json.dumps(pairs)})
        self._writer.finish()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Add a metadata record ("scenario", "run", "controller", ...).

        Args:
            name: the record's name.
            data: its string keys and values.
        """
        self._writer.add_metadata(name, data)

    def close(self) -> None:
        """Finish the file (its summary, so indexed readers open it) and close it; twice is once."""
        if not self._closed:
            self._closed = True
            if self.tally is not None:
                self._writer.add_metadata(TALLY_METADATA, self.tally.metadata())
            self._finish()
            self._file.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
