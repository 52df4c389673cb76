"""The summary section of testudo's MCAP files (testudo/logformat/mcap_log.py): what indexed
readers need.

Foxglove and Lichtblick open files with @mcap/core's indexed reader, which refuses a chunk
index without message indexes. Checked here with mcap's own Python records, against
an independent count of the file's messages (analysis/mcap_scan, which reads no summary).
"""

from __future__ import annotations

import json
import subprocess
import sys
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import DataEnd
from mcap.stream_reader import CRCValidationError, StreamReader
from test_analysis import plane

from testudo.analysis.mcap_scan import McapScan, log_times
from testudo.analysis.reader import read_run
from testudo.frontend.cli import main
from testudo.logformat import names
from testudo.logformat.mcap_log import McapLog, next_segment, segment_files, segment_key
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
    # 12 run messages per step, and the recorder's 2 derived ones (testudo/logformat/foxglove.py)
    assert stats.message_count == sum(counted.values()) == sc.run.steps * (12 + 2)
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


# ---------------------------------------------------------------------------------------------
# Segments: a long run rolls to run.001.mcap, ... each a whole file


def test_segment_names_follow_the_files_on_disk(tmp_path):
    first = tmp_path / "run.mcap"
    assert segment_key(first) == ("run", 0)
    assert segment_key(tmp_path / "run.012.mcap") == ("run", 12)
    assert next_segment(first) == tmp_path / "run.001.mcap"
    for name in ("run.mcap", "run.001.mcap", "run.003.mcap", "other.007.mcap"):
        (tmp_path / name).write_bytes(b"")
    # after every segment of the stem already there (a restarted recorder), not other stems
    assert next_segment(first) == tmp_path / "run.004.mcap"
    assert next_segment(tmp_path / "other.007.mcap") == tmp_path / "other.008.mcap"
    (tmp_path / "run.010.mcap").write_bytes(b"")
    names_in_order = [p.name for p in segment_files(tmp_path)]
    assert names_in_order == [
        "other.007.mcap", "run.mcap", "run.001.mcap", "run.003.mcap", "run.010.mcap",
    ]  # fmt: skip


def _replay(src: Path, log: McapLog) -> None:
    """Every message of `src` into `log`, in file order."""
    with open(src, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            log.write(channel.topic, msg.data, msg.log_time)


def test_rolled_segments_are_whole_files_and_read_as_one_run(tmp_path):
    sc = plane()
    whole = tmp_path / "whole.mcap"
    record_run(sc, whole)
    folder = tmp_path / "run"
    folder.mkdir()
    info = {"run_id": "sim", "steps": sc.run.steps}
    with McapLog(folder / "run.mcap", scenario_text=sc.text, run_info=info,
                 segment_bytes=96 * 1024) as log:  # fmt: skip
        _replay(whole, log)
    files = segment_files(folder)
    assert files == log.paths and len(files) >= 3
    assert [p.name for p in files[:3]] == ["run.mcap", "run.001.mcap", "run.002.mcap"]
    total: Counter = Counter()
    for f in files[:-1]:
        assert 96 * 1024 <= f.stat().st_size < 96 * 1024 + 32 * 1024 + 16 * 1024
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["scenario"]["toml"] == sc.text and meta["run"]["run_id"] == '"sim"'
        counted = scanned_counts(f)
        stats = summary.statistics.channel_message_counts
        assert {summary.channels[c].topic: n for c, n in stats.items()} == dict(counted)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
        total += counted
    assert total == scanned_counts(whole)
    one, parts = read_run(whole), read_run(folder)
    assert parts.steps == sc.run.steps and parts.complete and parts.warnings == ()
    np.testing.assert_array_equal(parts.z, one.z)
    np.testing.assert_array_equal(parts.fate, one.fate)
    topic = names.proxy_step("sim")
    assert log_times(folder, topic) == log_times(whole, topic)
    with pytest.raises(ValueError, match="segment_bytes must be 0"):
        McapLog(tmp_path / "x.mcap", scenario_text="", run_info={}, segment_bytes=-1)


# Run in a fresh interpreter: in the whole suite, state left by earlier tests in the same
# process was counted twice in CI (3.9 MB "held by the writer", which holds 58 KB), even with
# only the traces of this loop kept.
_MEASURE = """
import gc, json, sys, tracemalloc
from mcap.reader import make_reader
from testudo.logformat.mcap_log import McapLog
src, out, segment_bytes = sys.argv[1], sys.argv[2], int(sys.argv[3])
with open(src, "rb") as f:
    msgs = [(c.topic, m.data, m.log_time) for _, c, m in make_reader(f).iter_messages()]
gc.collect()
tracemalloc.start()
log = McapLog(out, scenario_text="", run_info={}, segment_bytes=segment_bytes)
for topic, data, t in msgs:
    log.write(topic, data, t)
gc.collect()
held = tracemalloc.get_traced_memory()[0]
tracemalloc.stop()
log.close()
chunks = 0
for p in log.paths:
    with open(p, "rb") as f:
        chunks += len(make_reader(f).get_summary().chunk_indexes)
print(json.dumps([held, chunks]))
"""


def _held_by_writer(src: Path, out: Path, segment_bytes: int) -> tuple[int, int]:
    """(bytes the writer holds just before close, chunks written): tracemalloc of McapLog."""
    argv = [sys.executable, "-P", "-c", _MEASURE, str(src), str(out), str(segment_bytes)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    held, chunks = json.loads(done.stdout.splitlines()[-1])
    return held, chunks


@pytest.mark.process
def test_index_memory_is_bounded_per_chunk_and_by_segments(tmp_path):
    """What the writer keeps until finish(): its chunk indexes wait on disk (mcap_log's
    _SpilledIndexes), so only the per-chunk step index (16 bytes a chunk) grows, beside the open
    segment's fixed cost (the chunk being built, up to 32 KiB raw, its compressed copy, the
    file's buffer: ~144 KB, counted in full in a fresh interpreter); with segments, only the
    current segment's."""
    src = tmp_path / "src.mcap"
    record_run(plane().with_overrides(steps=2000), src)
    held, chunks = _held_by_writer(src, tmp_path / "one.mcap", 0)
    assert chunks > 100
    fixed = 200 * 1024
    assert held < fixed + 64 * chunks, f"{held / chunks:.0f} bytes per chunk"
    (tmp_path / "seg").mkdir()
    rolled, chunks_rolled = _held_by_writer(src, tmp_path / "seg" / "run.mcap", 128 * 1024)
    assert chunks_rolled >= chunks
    print(f"held {held} B ({held / chunks:.0f} B/chunk, {chunks} chunks); segments {rolled} B")
    per_segment = 128 * 1024 // 4000 + 2  # chunks of >= 4 KB compressed in a 128 KiB segment
    assert rolled < fixed + 64 * per_segment, f"{rolled} bytes held with segments"


def test_negative_segment_size_is_a_one_line_usage_error(tmp_path, capsys):
    wedge = str(Path(__file__).resolve().parents[1] / "scenarios" / "formation-wedge.toml")
    record = ["record", "--connect", "tcp/127.0.0.1:9", "--run-id", "x", "--out",
              str(tmp_path / "x.mcap")]  # fmt: skip
    for argv in (["run", wedge, "--out", str(tmp_path / "run")], record):
        assert main([*argv, "--segment-mib", "-1"]) == 2
        err = capsys.readouterr().err
        assert err == "testudo: error: --segment-mib: must be 0 (off) or positive, got -1\n"
    assert not (tmp_path / "run").exists() and not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
def test_the_packed_write_path_writes_the_file_that_add_message_writes(tmp_path):
    """McapLog.write packs each Message record itself (mcap's add_message was most of a
    recorder's time at N = 1000): the file must be byte for byte add_message's, chunks,
    message indexes, statistics and CRCs included, on many channels and out-of-order times."""
    rng = np.random.default_rng(27)
    keys = [names.state("fast", i) for i in range(300)] + [names.proxy_step("fast")]
    msgs = [
        (keys[int(rng.integers(len(keys)))], rng.bytes(int(rng.integers(0, 400))),
         int(rng.integers(10**9, 2 * 10**9)))
        for _ in range(20_000)
    ]  # fmt: skip
    paths = []
    for packed in (True, False):
        path = tmp_path / f"{'packed' if packed else 'add_message'}.mcap"
        log = McapLog(path, scenario_text="x = 1", run_info={"run_id": "fast"})
        assert (log._chunk is not None) is True  # this mcap: the packed path is the one used
        if not packed:
            log._chunk = None  # mcap's own Writer.add_message
        for key, data, t in msgs:
            log.write(key, data, t)
        log.close()
        paths.append(path)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    with open(paths[0], "rb") as f:
        reader = make_reader(f)
        got = [
            (ch.topic, m.data, m.log_time)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
        assert reader.get_summary().statistics.message_count == len(msgs)
    assert got == msgs
