"""The end-of-run summary comes from the recorder's tally in the record's metadata, not from
reading the record: the same figures as the record gives, and printed with the reader gone."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest

import testudo.frontend.run_summary as run_summary
from testudo.frontend.run_report import print_summary
from testudo.logformat.tally import PENDING_MAX, RecordTally
from testudo.model.scenario import load_scenario
from testudo.network.simulated import record_realtime, record_run

ROOT = Path(__file__).resolve().parent.parent


def _record(tmp_path: Path, realtime: bool) -> tuple[Path, object]:
    sc = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=150)
    out = tmp_path / "run"
    out.mkdir()
    if realtime:
        sc = sc.as_realtime()
    (record_realtime if realtime else record_run)(sc, out / "run.mcap")
    return out, sc


@pytest.mark.parametrize("realtime", [False, True])
def test_the_tally_gives_what_the_record_gives(tmp_path, realtime):
    out, _ = _record(tmp_path, realtime)
    tally = run_summary.counts_from_tally(out, restarted=False)
    record = run_summary.counts_from_record(out)
    assert tally is not None and tally.steps == record.steps == 150
    assert tally.messages == record.messages >= 150 * 21  # 7 states, 6 packets, 7 inboxes, 1 step
    np.testing.assert_array_equal(tally.z_last, record.z_last)
    assert (tally.late_rate, tally.missed, tally.period_ms) == (
        record.late_rate, record.missed, record.period_ms,
    )  # fmt: skip
    assert (tally.late_rate is not None) is realtime
    assert run_summary.counts_from_tally(out, restarted=True) is None  # then the record is read


@pytest.mark.parametrize("realtime", [False, True])
def test_the_summary_prints_with_the_reader_patched_to_fail(tmp_path, monkeypatch, capsys,
                                                            realtime):  # fmt: skip
    out, sc = _record(tmp_path, realtime)
    run = types.SimpleNamespace(run_id="sim", out=out, sc=sc, children=[], first_step=None,
                                last_step=None, summary=None, horizon=None)  # fmt: skip
    print_summary(run)  # from the record, the tally hidden
    monkeypatch.setattr(run_summary, "counts_from_tally", lambda *a, **k: None)
    print_summary(run)
    from_record = capsys.readouterr().out.splitlines()
    monkeypatch.undo()

    def fail(*args, **kwargs):
        raise AssertionError("the summary read the record")

    monkeypatch.setattr(run_summary, "read_run", fail)
    print_summary(run)
    from_tally = capsys.readouterr().out.splitlines()
    assert from_tally == from_record[: len(from_tally)] == from_record[len(from_tally) :]
    assert "  steps completed: 150 of 150" in from_tally
    assert any(line.startswith("  consensus error at step 149: ") for line in from_tally)


def test_a_cut_record_has_no_tally_and_is_read(tmp_path):
    out, _ = _record(tmp_path, False)
    data = (out / "run.mcap").read_bytes()
    (out / "run.mcap").write_bytes(data[: len(data) // 2])
    assert run_summary.counts_from_tally(out, restarted=False) is None
    assert 0 < run_summary.counts_from_record(out).steps < 150


def test_the_tally_is_bounded_when_a_step_never_completes():
    """Agent 0's states stop at step 3: no step completes after it, and past PENDING_MAX
    pending steps the tally gives up rather than grow (the summary then reads the record)."""
    tally = RecordTally("r", 2)
    state = b'{"step":%d,"agent":%d}'
    seen = []
    for k in range(PENDING_MAX + 4):
        tally.feed("testudo/r/agent/1/state", state % (k, 1))
        tally.feed("testudo/r/proxy/step", b'{"step":%d,"attacked":[],"sent":2,"dropped":1,'
                   b'"delivered":1}' % k)  # fmt: skip
        if k < 3:
            tally.feed("testudo/r/agent/0/state", state % (k, 0))
        seen.append(tally.complete)
    assert seen[:3] == [1, 2, 3] and set(seen[3 : PENDING_MAX + 2]) == {3}
    assert seen[-1] is None and tally.messages == 2 * (PENDING_MAX + 4) + 3
    assert not tally._pending and not tally._states
    n = PENDING_MAX + 4
    assert (tally.sent, tally.dropped, tally.delivered) == (2 * n, n, n)  # the running sums


def test_a_message_that_does_not_decode_ends_the_tally():
    tally = RecordTally("r", 1)
    tally.feed("testudo/r/agent/0/state", b'{"step":0,"agent":0}')
    tally.feed("testudo/r/proxy/step", b'{"step":0,"attacked":[],"sent":0,"dropped":0,'
               b'"delivered":0}')  # fmt: skip
    assert tally.complete == 1
    tally.feed("testudo/r/proxy/step", b'{"step":1,"sent":"many"}')
    assert tally.complete is None and tally.messages == 3
