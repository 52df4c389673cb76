"""A finished MCAP file's summary section, read record by record without building its index.

mcap's own SeekingReader parses the whole summary into objects before it answers anything,
a ChunkIndex (with a dict of message index offsets) per chunk: ~2 KB a chunk, 40 MB for a
100,000-step formation-wedge record, just to read its metadata. This reads the Footer, walks
the summary's records by their lengths, and keeps only what is asked for: the channels'
topics, each chunk's offset (8 bytes each), and the metadata and attachments, read at the
offsets of their index records. A file without a summary (cut short) gives None.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
_FOOTER, _CHANNEL, _CHUNK_INDEX = 0x02, 0x04, 0x08
_ATTACHMENT, _ATTACHMENT_INDEX, _METADATA, _METADATA_INDEX = 0x09, 0x0A, 0x0C, 0x0D
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_FOOTER_SIZE = 9 + 20


@dataclasses.dataclass(frozen=True)
class McapSummary:
    """Channel topics by id, chunk offsets in file order, metadata records (name, {key:
    value}) and attachments (name, media type, data), in file order."""

    channels: dict[int, str]
    chunks: tuple[int, ...]
    metadata: tuple[tuple[str, dict[str, str]], ...]
    attachments: tuple[tuple[str, str, bytes], ...]


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode(), pos + 4 + n


def _string_map(buf: bytes, pos: int) -> dict[str, str]:
    (size,) = _U32.unpack_from(buf, pos)
    pos, end, out = pos + 4, pos + 4 + size, {}
    while pos < end:
        k, pos = _string(buf, pos)
        out[k], pos = _string(buf, pos)
    return out


def read_summary(path: str | Path) -> McapSummary | None:
    """The summary of a finished file, or None (no summary, cut short, or not MCAP)."""
    try:
        with open(path, "rb") as f:
            return _read(f)
    except (OSError, struct.error, UnicodeDecodeError, ValueError):
        return None


def _read(f) -> McapSummary | None:
    f.seek(0, 2)
    size = f.tell()
    if size < 2 * len(MAGIC) + _FOOTER_SIZE:
        return None
    f.seek(size - len(MAGIC) - _FOOTER_SIZE)
    footer = f.read(_FOOTER_SIZE + len(MAGIC))
    if footer[0] != _FOOTER or footer[-len(MAGIC) :] != MAGIC:
        return None
    (start,) = _U64.unpack_from(footer, 9)
    end = size - len(MAGIC) - _FOOTER_SIZE
    if start == 0 or start > end:
        return None
    channels: dict[int, str] = {}
    chunks: list[int] = []
    at_meta: list[int] = []
    at_attach: list[int] = []
    f.seek(start)
    pos = start
    while pos + 9 <= end:
        head = f.read(9)
        op = head[0]
        (length,) = _U64.unpack_from(head, 1)
        if op in (_CHANNEL, _CHUNK_INDEX, _METADATA_INDEX, _ATTACHMENT_INDEX):
            body = f.read(length)
            if op == _CHANNEL:
                channels[_U16.unpack_from(body, 0)[0]] = _string(body, 4)[0]
            elif op == _CHUNK_INDEX:
                chunks.append(_U64.unpack_from(body, 16)[0])
            else:
                (at_meta if op == _METADATA_INDEX else at_attach).append(
                    _U64.unpack_from(body, 0)[0]
                )
        pos += 9 + length
        f.seek(pos)
    metadata = []
    for offset in at_meta:
        body = _record(f, offset, _METADATA)
        name, p = _string(body, 0)
        metadata.append((name, _string_map(body, p)))
    attachments = []
    for offset in at_attach:  # log time, create time, name, media type, data
        body = _record(f, offset, _ATTACHMENT)
        name, p = _string(body, 16)
        media, p = _string(body, p)
        (n,) = _U64.unpack_from(body, p)
        attachments.append((name, media, body[p + 8 : p + 8 + n]))
    return McapSummary(channels, tuple(sorted(chunks)), tuple(metadata), tuple(attachments))


def _record(f, offset: int, op: int) -> bytes:
    f.seek(offset)
    head = f.read(9)
    if head[0] != op:
        raise ValueError(f"no record {op:#x} at {offset}")
    return f.read(_U64.unpack_from(head, 1)[0])
