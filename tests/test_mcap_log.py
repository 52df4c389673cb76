"""The summary section of testudo's MCAP files (network/mcap_log): what indexed readers need.

Foxglove and Lichtblick open files with @mcap/core's indexed reader, which refuses a chunk
index without message indexes (issue 17). Checked here with mcap's own Python records, against
an independent count of the file's messages (analysis/mcap_scan, which reads no summary).
"""

from __future__ import annotations

import zlib
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import DataEnd
from mcap.stream_reader import CRCValidationError, StreamReader
from test_analysis import plane

from testudo.analysis.mcap_scan import McapScan
from testudo.network.simulated import record_run


def scanned_counts(path: Path) -> Counter:
    """Messages per topic, counted by one pass over the data section."""
    topics: dict[int, str] = {}
    out: Counter = Counter()
    for rec in McapScan(path).records():
        if rec[0] == "channel":
            topics[rec[1]] = rec[2]
        elif rec[0] == "message":
            out[topics[rec[1]]] += 1
    return out


def test_simulate_record_writes_message_indexes_and_true_statistics(tmp_path):
    sc = plane()
    path = tmp_path / "run.mcap"
    record_run(sc, path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    stats = summary.statistics
    counted = scanned_counts(path)
    by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert by_topic == dict(counted)
    assert stats.message_count == sum(counted.values()) == sc.run.steps * 12
    assert stats.chunk_count == len(summary.chunk_indexes) > 1
    assert stats.channel_count == len(summary.channels) == len(counted)
    # Every chunk index points at one message index per channel in that chunk, and the
    # message indexes together list every message once.
    data = path.read_bytes()
    indexed: Counter = Counter()
    for ci in summary.chunk_indexes:
        assert ci.message_index_offsets, "a chunk index without message indexes"
        start = ci.chunk_start_offset + ci.chunk_length
        found = _message_indexes(data, start, ci.message_index_length)
        assert found.keys() == ci.message_index_offsets.keys()
        for cid, (offset, n) in found.items():
            assert ci.message_index_offsets[cid] == offset
            indexed[summary.channels[cid].topic] += n
    assert indexed == counted


def _message_indexes(data: bytes, start: int, length: int) -> dict[int, tuple[int, int]]:
    """channel id -> (file offset, entries) of the MessageIndex records (op 0x07) at `start`."""
    out, pos = {}, start
    while pos < start + length:
        op, size = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        assert op == 0x07, f"record {op:#x} among the message indexes"
        cid = int.from_bytes(data[pos + 9 : pos + 11], "little")
        entries = int.from_bytes(data[pos + 11 : pos + 15], "little") // 16  # (time, offset)
        out[cid] = (pos, entries)
        pos += 9 + size
    assert pos == start + length
    return out


def test_data_section_crc_is_written_and_checked(tmp_path):
    path = tmp_path / "run.mcap"
    record_run(plane().with_overrides(steps=50), path)
    with open(path, "rb") as f:
        records = list(StreamReader(f, skip_magic=False).records)
    [end] = [r for r in records if isinstance(r, DataEnd)]
    data = path.read_bytes()
    crc = end.data_section_crc.to_bytes(4, "little")
    stop = data.index(b"\x0f" + (4).to_bytes(8, "little") + crc)  # the DataEnd record
    assert end.data_section_crc == zlib.crc32(data[:stop]) != 0
    # One changed letter of the scenario metadata (outside every chunk, so only the data
    # section's CRC covers it): the CRC-checking reader refuses the file.
    at = data.index(sc_text := plane().text.encode()[:40])
    bad = data[:at] + sc_text.upper() + data[at + len(sc_text) :]
    (tmp_path / "bad.mcap").write_bytes(bad)
    refused = pytest.raises(CRCValidationError, match="crc validation failed in DataEnd")
    with open(tmp_path / "bad.mcap", "rb") as f, refused:
        list(StreamReader(f, validate_crcs=True).records)
