"""A 100,000-step `testudo run` with attacks: every process's memory stays flat and
nothing is lost. Chosen size: the wedge with 3 followers (4 agents in one agent process),
unpaced, no dashboard; the RSS of every process is sampled with psutil over the run."""

from __future__ import annotations

import numpy as np
import psutil
import pytest
from mcap.reader import make_reader
from test_faults import WEDGE, LiveRun, role_argv, runs  # noqa: F401  (the fixture)

from testudo.logformat import names

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]
T = 100_000


def three_followers(tmp_path):
    text = WEDGE.read_text()
    cut = text.index("[[followers]]\nx0 = [-2.0, -3.0")
    text = text[:cut] + text[text.index("[topology]") :]
    text = text.replace(
        "edges = [[0, 1], [0, 4], [1, 2], [2, 3], [4, 5], [5, 6], [2, 1], [5, 4]]",
        "edges = [[0, 1], [1, 2], [2, 3], [2, 1]]",
    )
    path = tmp_path / "wedge-3.toml"
    path.write_text(text)
    return path


def test_100k_steps_memory_flat_nothing_lost(tmp_path, runs):  # noqa: F811
    rid = "fmem"
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--agents-per-process", "4",
                scenario=three_followers(tmp_path))  # fmt: skip
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    samples: dict[str, list[tuple[int, int]]] = {}
    k = 0
    while k < T - 1:
        k = r.until(step_key, lambda m, k=k: m["step"] >= min(k + 2000, T - 1), timeout=120)["step"]
        for p in psutil.Process(r.proc.pid).children():
            try:
                role = role_argv(p)[0]
                samples.setdefault(role, []).append((k, p.memory_info().rss))
            except (psutil.NoSuchProcess, IndexError):
                pass
    out = r.finish(timeout=300)
    assert r.proc.returncode == 0, out
    slopes = {}
    for role, pts in samples.items():
        steps, rss = np.array(pts, dtype=float).T
        late = steps >= T / 4  # after warm-up (allocator arenas, Zenoh buffers)
        slopes[role] = float(np.polyfit(steps[late], rss[late], 1)[0])
    print("RSS slope bytes/step:", {k: round(v, 2) for k, v in slopes.items()})
    print("RSS MiB at the end:", {k: round(v[-1][1] / 2**20, 1) for k, v in samples.items()})
    with open(r.out / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {
        summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()
    }
    for i in range(4):
        assert counts[names.state(rid, i)] == T and counts[names.packet(rid, i)] == T
    for i in range(1, 4):
        assert counts[names.inbox(rid, i)] == T
    assert counts[names.proxy_step(rid)] == T
    assert names.rejected(rid) not in counts
    # The recorder's only growth is the MCAP writer's in-memory chunk index (one ChunkIndex,
    # with per-channel message index offsets, per 32 KiB chunk, kept for the summary section).
    # RSS with chunk indexes alone was ~1.3 KB per chunk; the message index offsets that
    # Foxglove's reader needs add ~1 KB per chunk (tracemalloc: 405 -> 1385 B per
    # chunk, docs/faults-and-security.md). Bound it per chunk.
    chunks = len(summary.chunk_indexes)
    assert slopes.pop("record") * T < 3000 * chunks, "the recorder grows beyond its index"
    for role, slope in slopes.items():
        assert slope < 100, f"{role}: RSS grows {slope:.1f} bytes/step"  # < 10 MB per 100k
