"""testudo's MCAP files in the reference TypeScript readers, the ones Foxglove and Lichtblick use.

tests/mcap_ts/read.mjs drives @mcap/core (with @mcap/nodejs and @mcap/support, pinned by
tests/mcap_ts/package-lock.json and installed by scripts/ensure-mcap-ts.sh, which `make test`
and the fixture below both run: these tests never skip). Per channel it reports the message
count, the steps and a digest of the messages; each is compared with testudo's reader
(analysis/mcap_scan, analysis/reader) and with mcap's Python NonSeekingReader.
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
from collections import defaultdict
from pathlib import Path

import pytest
from conftest import ROOT
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from test_faults import WEDGE, LiveRun, runs  # noqa: F401  (the fixture)
from test_runtime import cli

from testudo.analysis.mcap_scan import McapScan
from testudo.frontend.cli import main
from testudo.logformat import names
from testudo.logformat.mcap_log import segment_files

TS = ROOT / "tests" / "mcap_ts"


@pytest.fixture(scope="module")
def node_reader():
    """`read(mode, *paths)` -> one dict per file from read.mjs (installed first if need be)."""
    subprocess.run(["bash", str(ROOT / "scripts" / "ensure-mcap-ts.sh")], check=True)

    def read(mode: str, *paths: Path) -> list[dict]:
        done = subprocess.run(
            ["node", str(TS / "read.mjs"), mode, *map(str, paths)],
            cwd=TS, capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        return [json.loads(line) for line in done.stdout.splitlines()]

    return read


def scanned_counts(path: Path) -> dict[str, int]:
    """Messages per topic by testudo's own pass over the file (analysis/mcap_scan)."""
    topics: dict[int, str] = {}
    out: dict[str, int] = defaultdict(int)
    for rec in McapScan(path).records():
        if rec[0] == "channel":
            topics[rec[1]] = rec[2]
        elif rec[0] == "message":
            out[topics[rec[1]]] += 1
    return dict(out)


def python_digests(path: Path) -> tuple[dict[str, str], bool]:
    """read.mjs's digest per topic, from mcap's NonSeekingReader (CRCs checked), and whether
    the file read to its end; a cut file is read up to the break."""
    lines: dict[str, list[str]] = defaultdict(list)
    whole = True
    with open(path, "rb") as f:
        try:
            for _, ch, m in NonSeekingReader(f, validate_crcs=True).iter_messages(
                log_time_order=False
            ):
                sha = hashlib.sha256(m.data).hexdigest()
                lines[ch.topic].append(f"{m.log_time} {m.sequence} {sha}")
        except (McapError, EOFError, ValueError):
            whole = False
    joined = {t: "\n".join(sorted(v)).encode() for t, v in lines.items()}
    return {t: hashlib.sha256(v).hexdigest() for t, v in joined.items()}, whole


def assert_opens_whole(
    node_reader, path: Path, metadata: tuple[str, ...] = ("scenario", "run")
) -> dict[str, int]:
    """The indexed and the stream reader both read all of `path`, as the Python readers do."""
    counts = scanned_counts(path)
    digests, whole = python_digests(path)
    assert whole and counts
    [ix] = node_reader("indexed", path)
    assert ix["ok"], ix.get("error")
    assert ix["withMessageIndexes"] == ix["chunks"] == ix["statistics"]["chunkCount"] > 0
    # then what the writer puts at the end: its per-chunk step index, and the tally (the
    # summary's counts) in the last segment
    opening, closing = ix["metadata"][: len(metadata)], ix["metadata"][len(metadata) :]
    assert opening == list(metadata)
    assert closing in (["chunk_steps"], ["record_tally", "chunk_steps"]), closing
    assert {t: c["count"] for t, c in ix["channels"].items()} == counts
    assert ix["statistics"]["channels"] == counts
    assert ix["statistics"]["messageCount"] == sum(counts.values())
    assert {t: c["digest"] for t, c in ix["channels"].items()} == digests
    [st] = node_reader("stream", path)
    assert st["ok"] and st["done"] and st["bytesRemaining"] == 0, st["error"]
    assert {t: c["digest"] for t, c in st["channels"].items()} == digests
    return counts


@pytest.mark.process
def test_simulate_record_opens_in_the_reference_readers(node_reader, tmp_path):
    path = tmp_path / "sim.mcap"
    assert main(["simulate", str(WEDGE), "--steps", "300", "--record", str(path)]) == 0
    counts = assert_opens_whole(node_reader, path)
    assert counts[names.state("sim", 6)] == counts[names.proxy_step("sim")] == 300


@pytest.mark.process
def test_a_record_with_a_user_controller_opens_in_the_reference_readers(node_reader, tmp_path):
    """Its "controller" metadata and the source attachment (CRC checked by the stream reader)."""
    path = tmp_path / "byoc.mcap"
    scenario = ROOT / "scenarios" / "wedge-controller-triggered.toml"
    assert main(["simulate", str(scenario), "--steps", "100", "--record", str(path)]) == 0
    counts = assert_opens_whole(node_reader, path, ("scenario", "run", "controller"))
    assert counts[names.state("sim", 6)] == 100


@pytest.mark.zenoh
def test_finished_run_opens_in_the_reference_readers(node_reader, tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(
        cli("run", str(WEDGE), "--steps", "300", "--out", str(out), "--run-id", "ts",
            "--quiet", "--no-dashboard"),
        cwd=ROOT, capture_output=True, text=True, timeout=180, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    counts = assert_opens_whole(node_reader, out / "run.mcap")
    for i in range(7):
        assert counts[names.state("ts", i)] == 300
    assert counts[names.proxy_summary("ts")] == 1


@pytest.mark.zenoh
def test_recorder_killed_stream_reader_reads_to_the_break(node_reader, tmp_path, runs, capsys):  # noqa: F811
    T, rid = 400, "tskill"
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "60")
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    k = r.until(step_key, lambda m: m["step"] >= 150, timeout=60)["step"]
    r.child("record").send_signal(signal.SIGKILL)
    r.until(step_key, lambda m: m["step"] >= k + 60, timeout=30)
    out = r.finish()
    assert r.proc.returncode == 0, out
    cut, second = r.out / "run.mcap", r.out / "run.001.mcap"
    # The killed recorder's file has no summary: the indexed reader refuses it (as Foxglove
    # would), the CRC-checking stream reader reads it up to the break, like the Python readers.
    [ix] = node_reader("indexed", cut)
    assert not ix["ok"]
    [st] = node_reader("stream", cut)
    assert st["ok"] and not st["done"], st["error"]
    digests, whole = python_digests(cut)
    assert not whole
    assert {t: c["digest"] for t, c in st["channels"].items()} == digests, st["error"]
    assert {t: c["count"] for t, c in st["channels"].items()} == scanned_counts(cut)
    # The complete steps by the stream reader's messages: every state and the proxy's record.
    need = [names.state(rid, i) for i in range(7)] + [step_key]
    have = [set(st["channels"][t]["steps"]) for t in need]
    complete = next(k for k in range(T + 1) if not all(k in s for s in have))
    assert 100 < complete < T, f"killed at step {k}, {complete} complete steps in the file"
    capsys.readouterr()
    assert main(["analyze", str(cut), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == complete
    # The restarted recorder's segment is whole and opens on its own.
    assert_opens_whole(node_reader, second)


@pytest.mark.zenoh
def test_each_recorder_segment_opens_alone(node_reader, tmp_path, capsys):
    T, out = 2000, tmp_path / "run"
    done = subprocess.run(
        cli("run", str(WEDGE), "--steps", str(T), "--out", str(out), "--run-id", "tsseg",
            "--quiet", "--no-dashboard", "--segment-mib", "1"),
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    files = segment_files(out)
    assert [f.name for f in files[:2]] == ["run.mcap", "run.001.mcap"]
    total: dict[str, int] = defaultdict(int)
    for f in files:
        for topic, n in assert_opens_whole(node_reader, f).items():
            total[topic] += n
    for i in range(7):
        assert total[names.state("tsseg", i)] == T
    assert total[names.proxy_step("tsseg")] == T
    capsys.readouterr()
    assert main(["analyze", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == T
