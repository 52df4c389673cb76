"""Where a finished MCAP file keeps what: its summary section, read without the data.

A finished record ends with a summary (mcap's Footer, chunk indexes, channels, metadata and
attachment indexes). From it a reader learns where every chunk starts, the channels (whose
records sit in the chunk where each was first used, so a reader that skips chunks needs them
from here), the metadata and the attachments, without reading a message. testudo's writer
adds, per file, the steps each chunk holds (metadata STEPS_METADATA, testudo.logformat.mcap_log):
a window of steps then reads only the chunks that hold it. A salvaged file (no summary) or
one of another writer has no such index: :func:`file_index` returns None and the reader
scans it from the start.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from testudo.logformat.mcap_log import STEPS_METADATA
from testudo.logformat.mcap_summary import read_summary


@dataclasses.dataclass(frozen=True)
class FileIndex:
    """A finished file's summary: channel topics by id, chunk offsets in file order, each
    chunk's (first, last) step (None without testudo's step index; (-1, -1): a chunk with no
    message of a step), metadata records and attachments (name, media type, data)."""

    channels: dict[int, str]
    chunks: tuple[int, ...]
    steps: tuple[tuple[int, int], ...] | None
    metadata: tuple[tuple[str, dict[str, str]], ...]
    attachments: tuple[tuple[str, str, bytes], ...]

    def chunks_of(self, lo: int, hi: int) -> list[int] | None:
        """The offsets of the chunks holding a message of a step in [lo, hi) (None: no index)."""
        if self.steps is None:
            return None
        return [c for c, (a, b) in zip(self.chunks, self.steps, strict=True)
                if a >= 0 and a < hi and b >= lo]  # fmt: skip

    def last_step(self) -> int | None:
        """The last step of any message in the file, by the index (None: no index or none)."""
        if not self.steps:
            return None
        top = max(b for _, b in self.steps)
        return top if top >= 0 else None


def file_index(path: str | Path) -> FileIndex | None:
    """The summary of a finished file, or None (cut short, unindexed, or not readable so)."""
    summary = read_summary(path)
    if summary is None or not summary.chunks:
        return None
    steps = None
    for name, data in summary.metadata:
        if name == STEPS_METADATA:
            pairs = json.loads(data["chunks"])
            if len(pairs) == len(summary.chunks):
                steps = tuple((int(a), int(b)) for a, b in pairs)
    return FileIndex(
        channels=summary.channels,
        chunks=summary.chunks,
        steps=steps,
        metadata=summary.metadata,
        attachments=summary.attachments,
    )
