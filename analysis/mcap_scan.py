"""One pass over the records of an MCAP file, read as it goes: testudo's low-level MCAP reader.

A small reader of our own rather than mcap's StreamReader: that one builds a Python object per
record and takes ~10 s for a 10,000-step run; this takes ~2 s. It reads what StreamReader /
NonSeekingReader read (tests/test_analysis.py checks the two agree), needs no summary section,
and stops at the first record that runs past the end of a cut-short file (kill -9 of the
writer), keeping everything before it. It holds one chunk at a time, never the file.
testudo.analysis.reader builds runs on it; the bench counts its recorder's messages with it.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import lz4.frame
import zstandard

from testudo.logformat.mcap_log import segment_files
from testudo.model.errors import RunFileError

MAGIC = b"\x89MCAP0\r\n"
_CHANNEL, _MESSAGE, _CHUNK, _METADATA, _DATA_END, _FOOTER = 0x04, 0x05, 0x06, 0x0C, 0x0F, 0x02
_ATTACHMENT = 0x09
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MESSAGE_HEAD = struct.Struct("<BQHIQ")  # opcode, length, channel id, sequence, log time
_MESSAGE_DATA = 9 + 22  # a message record's payload starts after its opcode, length and head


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
    """The records of one MCAP file, in file order, read from the file as they come.

    Iterate :meth:`records` for ("channel", id, topic), ("message", channel id, log time ns,
    payload), ("metadata", name, {key: value}) and ("attachment", name, media type, data)
    tuples. Afterwards `complete` says whether the data section ended properly and `problem`
    why not (cut short or a corrupt record). The file is read record by record (a chunk, ~32
    KiB, at a time), never whole; records a reader has no use for (message indexes, schemas,
    the summary) are skipped by seeking. `chunks_read` counts the chunks decompressed.
    :meth:`chunk_records` reads chosen chunks only, by their offsets (the summary's chunk
    indexes: testudo.analysis.mcap_index).

    Args:
        path: the MCAP file.
        batch: yield each chunk's messages as one ("batch", {channel id: (log times,
            payloads)}) record, after the chunk's channel records, in place of one
            ("message", ...) tuple each: per channel in file order, the order across channels
            within a chunk is not kept (:func:`chunk_messages` has it). A reader then decodes
            a channel's messages of a chunk at once (testudo.analysis.reader); messages
            outside chunks come one by one.
    """

    def __init__(self, path: str | Path, *, batch: bool = False) -> None:
        self.path = Path(path)
        self.batch = batch
        try:
            self._file = open(self.path, "rb", buffering=1 << 16)  # noqa: SIM115 - closed in close()
            self.size = os.fstat(self._file.fileno()).st_size
        except OSError as exc:
            raise RunFileError(f"{self.path}: cannot read: {exc.strerror}") from None
        head = self._file.read(len(MAGIC))
        if len(head) < len(MAGIC):
            self.close()
            raise RunFileError(f"{self.path}: empty or not an MCAP file ({len(head)} bytes)")
        if head != MAGIC:
            self.close()
            raise RunFileError(f"{self.path}: not an MCAP file")
        self.complete = False
        self.problem: str | None = None
        self.messages = 0
        self.chunks_read = 0

    def close(self) -> None:
        """Close the record's file."""
        self._file.close()

    def __enter__(self) -> McapScan:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def records(self) -> Iterator[tuple]:
        """Every record of the data section, in file order (see the class); stops at the first
        corrupt one and says so in `problem` (what came before it is kept)."""
        try:
            self.complete = yield from self._top(len(MAGIC))
        except Exception as exc:  # a corrupt record: keep what came before it
            self.problem = f"{self.path}: unreadable record after {self.messages} messages ({exc})"
            return
        if not self.complete:
            self.problem = f"{self.path}: cut short after {self.messages} messages"

    def chunk_records(self, offsets: list[int]) -> Iterator[tuple]:
        """The records of the chunks that start at `offsets` (in that order), and only those."""
        for offset in offsets:
            self._file.seek(offset)
            head = self._file.read(9)
            (length,) = _U64.unpack_from(head, 1)
            yield from self._chunk(self._file.read(length))

    def _top(self, pos: int) -> Iterator[tuple]:
        """Records from `pos`; returns True when the data section ended (DataEnd / Footer)."""
        f, end = self._file, self.size
        f.seek(pos)
        while pos + 9 <= end:
            head = f.read(9)
            op = head[0]
            (length,) = _U64.unpack_from(head, 1)
            pos += 9 + length
            if pos > end:
                return False  # this record was cut off: everything before it is kept
            if op in (_MESSAGE, _CHUNK, _CHANNEL, _METADATA, _ATTACHMENT):
                data = f.read(length)
                if op == _CHUNK:
                    yield from self._chunk(data)
                else:
                    yield from self._inner(memoryview(data), 0, op, length)
            elif op in (_DATA_END, _FOOTER):
                return True
            else:
                f.seek(pos)
        return False

    def _chunk(self, data: bytes) -> Iterator[tuple]:
        buf = memoryview(data)
        (size,) = _U64.unpack_from(buf, 16)
        compression, p = _string(buf, 28)
        (n,) = _U64.unpack_from(buf, p)
        inner = memoryview(_decompress(compression, buf[p + 8 : p + 8 + n], size))
        self.chunks_read += 1
        if self.batch:
            yield from self._batch(inner)
            return
        pos, end = 0, len(inner)
        while pos + 9 <= end:
            op = inner[pos]
            (length,) = _U64.unpack_from(inner, pos + 1)
            if pos + 9 + length > end:
                return
            yield from self._inner(inner, pos + 9, op, length)
            pos += 9 + length

    def _batch(self, inner: memoryview) -> Iterator[tuple]:
        """A chunk's channel records, then its messages as one ("batch", groups) record."""
        groups: dict[int, tuple[list[int], list[memoryview]]] = {}
        head, u64 = _MESSAGE_HEAD.unpack_from, _U64.unpack_from
        pos, end, n = 0, len(inner), 0
        while pos + 9 <= end:
            op = inner[pos]
            (length,) = u64(inner, pos + 1)
            stop = pos + 9 + length
            if stop > end:
                break
            if op == _MESSAGE:
                _, _, cid, _, log_ns = head(inner, pos)
                group = groups.get(cid)
                if group is None:
                    group = groups[cid] = ([], [])
                group[0].append(log_ns)
                group[1].append(inner[pos + _MESSAGE_DATA : stop])
                n += 1
            elif op == _CHANNEL:
                yield from self._inner(inner, pos + 9, op, length)
            pos = stop
        self.messages += n
        if groups:
            yield ("batch", groups, inner)

    def _inner(self, buf: memoryview, body: int, op: int, length: int) -> Iterator[tuple]:
        """The tuple of one record whose body starts at `body` (none for other records)."""
        if op == _MESSAGE:
            self.messages += 1
            (cid,) = _U16.unpack_from(buf, body)
            yield (
                "message",
                cid,
                _U64.unpack_from(buf, body + 6)[0],
                buf[body + 22 : body + length],
            )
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


def chunk_messages(inner: memoryview) -> Iterator[tuple[int, int, memoryview]]:
    """(channel id, log time ns, payload) of each message of a decompressed chunk, in order."""
    pos, end = 0, len(inner)
    while pos + 9 <= end:
        (length,) = _U64.unpack_from(inner, pos + 1)
        stop = pos + 9 + length
        if stop > end:
            return
        if inner[pos] == _MESSAGE:
            _, _, cid, _, log_ns = _MESSAGE_HEAD.unpack_from(inner, pos)
            yield cid, log_ns, inner[pos + _MESSAGE_DATA : stop]
        pos = stop


def log_times(path: str | Path, topic: str) -> list[int]:
    """The log times (ns) of every message on `topic` in a file, or in every segment of a run's
    folder in segment order (testudo.logformat.mcap_log.segment_files), in file order."""
    path = Path(path)
    out = []
    for f in segment_files(path) if path.is_dir() else [path]:
        ids: set[int] = set()  # channel ids are per file
        with McapScan(f) as scan:
            for rec in scan.records():
                if rec[0] == "channel" and rec[2] == topic:
                    ids.add(rec[1])
                elif rec[0] == "message" and rec[1] in ids:
                    out.append(rec[2])
    return out
