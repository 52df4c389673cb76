"""One sequential pass over the records of an MCAP file: testudo's low-level MCAP reader.

A small reader of our own rather than mcap's StreamReader: that one builds a Python object per
record and takes ~10 s for a 10,000-step run; this takes ~2 s. It reads what StreamReader /
NonSeekingReader read (tests/test_analysis.py checks the two agree), needs no summary section,
and stops at the first record that runs past the end of a cut-short file (kill -9 of the
writer), keeping everything before it. testudo.analysis.reader builds runs on it; the bench
counts its recorder's messages with it.
"""

from __future__ import annotations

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
        """Every record of the file, in file order; stops at the first corrupt one and says so
        in `problem` (what came before it is kept).
        """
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


def log_times(path: str | Path, topic: str) -> list[int]:
    """The log times (ns) of every message on `topic` in a file, or in every segment of a run's
    folder in segment order (testudo.logformat.mcap_log.segment_files), in file order."""
    path = Path(path)
    out = []
    for f in segment_files(path) if path.is_dir() else [path]:
        ids: set[int] = set()  # channel ids are per file
        for rec in McapScan(f).records():
            if rec[0] == "channel" and rec[2] == topic:
                ids.add(rec[1])
            elif rec[0] == "message" and rec[1] in ids:
                out.append(rec[2])
    return out
