"""The streamed reader: equal to the reader before it, bounded in memory, and windows that
decompress only the chunks that hold them."""

from __future__ import annotations

import dataclasses
import io
import subprocess
import sys
import tracemalloc
from pathlib import Path

import msgspec
import numpy as np
import pytest
from legacy_reader import assert_reads_alike
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

import testudo.analysis.mcap_scan as mcap_scan
from testudo.analysis.reader import read_run
from testudo.logformat import names
from testudo.logformat.mcap_log import McapLog
from testudo.model.errors import ArgumentError
from testudo.model.scenario import load_scenario
from testudo.network.simulated import record_realtime, record_run

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
TILE, TILES = 500, 40  # a 20,000-step record made of one 500-step run, its steps shifted
WINDOW = (12_345, 13_345)


def _arrays(run) -> dict[str, np.ndarray]:
    return {f.name: getattr(run, f.name) for f in dataclasses.fields(run)
            if isinstance(getattr(run, f.name), np.ndarray)}  # fmt: skip


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_reads_as_before_lockstep_realtime_and_salvaged(name, tmp_path):
    """On each shipped scenario's record, in lockstep and in real time, whole and cut off
    mid-chunk, the streamed reader gives what the reader before it gave (every array, every
    field, the analysis's to_dict())."""
    sc = load_scenario(ROOT / "scenarios" / f"{name}.toml").with_overrides(steps=120)
    lock, real = tmp_path / "lock.mcap", tmp_path / "real.mcap"
    record_run(sc, lock)
    paths = [lock]
    record_realtime(sc, real)
    paths.append(real)
    for path in paths:
        assert_reads_alike(path)
        data = path.read_bytes()
        for frac in (0.37, 0.81):
            cut = tmp_path / f"cut-{frac}-{path.name}"
            cut.write_bytes(data[: int(len(data) * frac)])
            assert read_run(cut).warnings  # salvaged: it says so
            assert_reads_alike(cut)


def _tile(short: Path, path: Path, tiles: int, *, segment_bytes: int = 0) -> None:
    """`tiles` copies of a recorded run, steps shifted by its length each time."""
    with open(short, "rb") as f:
        reader = make_reader(f)
        run = next(m for m in reader.iter_metadata() if m.name == "run")
        steps = int(run.metadata["steps"])
        msgs = [(c.topic, msgspec.json.decode(m.data), m.log_time)
                for _, c, m in reader.iter_messages(log_time_order=False)
                if c.topic not in names.DERIVED_TOPICS]  # fmt: skip
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml")
    long_sc = sc.with_overrides(steps=steps * tiles)
    info = {"run_id": "sim", "steps": steps * tiles}
    with McapLog(path, scenario_text=long_sc.text, run_info=info,
                 segment_bytes=segment_bytes) as log:  # fmt: skip
        for r in range(tiles):
            shift = steps * r
            for topic, obj, t in msgs:
                obj = dict(obj, step=obj["step"] + shift)
                if "packets" in obj:  # an inbox: its packets and drops are of its steps
                    obj["packets"] = [dict(p, step=p["step"] + shift) for p in obj["packets"]]
                    obj["drops"] = [[s, k + shift, by] for s, k, by in obj.get("drops", [])]
                log.write(topic, msgspec.json.encode(obj), t + r * 10**11)


@pytest.fixture(scope="module")
def long_record(tmp_path_factory):
    """(path, the run read whole under tracemalloc, its peak in bytes)."""
    tmp = tmp_path_factory.mktemp("long")
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=TILE)
    short = tmp / "short.mcap"
    record_run(sc, short)
    path = tmp / "long.mcap"
    _tile(short, path, TILES)
    tracemalloc.start()
    try:
        run = read_run(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(run.z[3 * TILE : 4 * TILE], read_run(short).z)
    return path, run, peak


@pytest.mark.slow  # the 20,000-step record: in make test, not make check
def test_a_20000_step_record_reads_within_four_times_its_arrays(long_record):
    path, run, peak = long_record
    assert run.steps == TILE * TILES and not run.warnings
    size = sum(a.nbytes for a in _arrays(run).values())
    assert peak < 4 * size, f"peak {peak / 2**20:.1f} MiB for {size / 2**20:.1f} MiB of arrays"
    assert size < path.stat().st_size  # and the arrays are smaller than the file


def _chunks_holding(path: Path, lo: int, hi: int) -> list[int]:
    """The offsets of the chunks with a message of a step in [lo, hi), found with mcap's own
    summary, stream reader and chunk decoder (not testudo's step index)."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        index = sorted(
            make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset
        )
    found = []
    for ci in index:
        raw = io.BytesIO(data[ci.chunk_start_offset : ci.chunk_start_offset + ci.chunk_length])
        chunk = next(iter(StreamReader(raw, skip_magic=True, emit_chunks=True).records))
        steps = [msgspec.json.decode(m.data).get("step") for m in breakup_chunk(chunk)
                 if isinstance(m, Message) and m.data[:1] == b"{"]  # fmt: skip
        if any(isinstance(k, int) and lo <= k < hi for k in steps):
            found.append(ci.chunk_start_offset)
    return found


@pytest.mark.slow  # the 20,000-step record: in make test, not make check
def test_a_window_decompresses_only_the_chunks_that_hold_it(long_record, monkeypatch):
    path, full, _ = long_record
    lo, hi = WINDOW
    seeks: list[int] = []
    decompressed = []
    real_records, real_decompress = mcap_scan.McapScan.chunk_records, mcap_scan._decompress

    def chunk_records(self, offsets):
        seeks.extend(offsets)
        return real_records(self, offsets)

    def decompress(*args):
        decompressed.append(1)
        return real_decompress(*args)

    monkeypatch.setattr(mcap_scan.McapScan, "chunk_records", chunk_records)
    monkeypatch.setattr(mcap_scan, "_decompress", decompress)
    win = read_run(path, steps=slice(lo, hi))
    want = _chunks_holding(path, lo, hi)
    assert seeks == want and len(decompressed) == len(want)
    with open(path, "rb") as f:
        total = len(make_reader(f).get_summary().chunk_indexes)
    assert len(want) < total / 10  # a window of a twentieth of the run
    assert win.steps == hi - lo and win.first_step == lo and not win.warnings
    np.testing.assert_array_equal(win.t, full.t[lo:hi])
    for name, a in _arrays(win).items():
        if name == "packets_sent":
            continue
        np.testing.assert_array_equal(a, getattr(full, name)[lo:hi], err_msg=name)
    np.testing.assert_array_equal(
        win.packets_sent, np.isfinite(full.packet_x_hat[lo:hi, :, 0]).sum(axis=0)
    )


@pytest.mark.slow  # the 20,000-step record: in make test, not make check
def test_a_window_of_a_salvaged_record_is_scanned_for(long_record, tmp_path_factory):
    """No summary, no index: the window is found by reading from the start, the same rows."""
    path, full, _ = long_record
    cut = tmp_path_factory.mktemp("cut") / "cut.mcap"  # not tmp_path: too long to read twice
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.9)])
    lo, hi = 1000, 1700
    win = read_run(cut, steps=slice(lo, hi))
    assert win.steps == hi - lo
    for name in ("x", "z", "x_hat", "u", "attacked", "fate", "delay", "sent"):
        np.testing.assert_array_equal(getattr(win, name), getattr(full, name)[lo:hi])


def test_segments_read_as_one_run_and_a_window_across_them(tmp_path):
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=200)
    short = tmp_path / "short.mcap"
    record_run(sc, short)
    folder = tmp_path / "run"
    folder.mkdir()
    _tile(short, folder / "run.mcap", 3, segment_bytes=100_000)
    assert len(list(folder.glob("*.mcap"))) > 2
    assert_reads_alike(folder)
    full = read_run(folder)
    win = read_run(folder, steps=slice(150, 450))
    np.testing.assert_array_equal(win.z, full.z[150:450])


@pytest.mark.parametrize(
    ("window", "match"),
    [
        (slice(5, 3), r"^steps: 5:3 is negative, empty or reversed .* has steps 0:300\)$"),
        (slice(-1, 3), r"^steps: -1:3 is negative"),
        (slice(250, 301), r"^steps: 250:301 is outside the record \(.* has steps 0:300\)$"),
        (slice("a", 3), r"^steps: a:3 is not a window A:B of whole steps \(.* 0:300\)$"),
        (slice(0, 10, 2), r"^steps: 0:10:2 is not a window"),
    ],
)
def test_a_bad_window_names_the_record_s_steps(tmp_path, window, match):
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=300)
    path = tmp_path / "run.mcap"
    record_run(sc, path)
    with pytest.raises(ArgumentError, match=match):
        read_run(path, steps=window)


@pytest.mark.process  # the CLI in a process
def test_analyze_steps_flag(tmp_path):
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=300)
    path = tmp_path / "run.mcap"
    record_run(sc, path)
    base = [sys.executable, "-m", "testudo", "analyze", str(path), "--json", "--steps"]
    ok = subprocess.run([*base, "100:200"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert msgspec.json.decode(ok.stdout)["steps"] == 100
    for bad, what in (("200:100", "negative, empty or reversed"), ("x:5", "not a window"),
                      ("0:301", "outside the record"), ("7", "not a window")):  # fmt: skip
        proc = subprocess.run([*base, bad], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and proc.stdout == ""
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
        assert proc.stderr.startswith("testudo: error: --steps: ") and what in proc.stderr
        assert f"{path} has steps 0:300)" in proc.stderr


BAD_STEP = 150  # the step whose state is written unreadable


def test_an_unreadable_message_ends_the_read_there_as_before(tmp_path):
    """A payload that does not decode, inside a chunk: that chunk's channels do not decode in
    one call, its messages are read one by one in file order, and the read stops at the bad
    one, as the reader before it did (the same arrays, the same warning and count)."""
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=300)
    good, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    record_run(sc, good)
    with open(good, "rb") as f:
        reader = make_reader(f)
        run = next(m for m in reader.iter_metadata() if m.name == "run")
        msgs = [(c.topic, m.data, m.log_time)
                for _, c, m in reader.iter_messages(log_time_order=False)
                if c.topic not in names.DERIVED_TOPICS]  # fmt: skip
    info = {k: msgspec.json.decode(v) for k, v in run.metadata.items()}
    target = names.state(info["run_id"], 3)
    with McapLog(bad, scenario_text=sc.text, run_info=info) as log:
        for topic, data, t in msgs:
            if topic == target and msgspec.json.decode(data)["step"] == BAD_STEP:
                data = data[: len(data) // 2]  # cut in the middle: not JSON
            log.write(topic, data, t)
    got = read_run(bad)
    assert any("unreadable message after" in w for w in got.warnings)
    assert BAD_STEP - 2 <= got.steps <= BAD_STEP  # what came before the bad message is kept
    assert_reads_alike(bad)
