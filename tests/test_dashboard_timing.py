"""The dashboard's timing panel, transport-free: the tally fed message by message against
counts made by hand, and the replay's panel on a `simulate --realtime --record` file against
an independent count of the record's fates, read straight from the MCAP file."""

from __future__ import annotations

import json
import math
import re
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader

from testudo.analysis.reader import read_run
from testudo.analysis.timing import timing_report
from testudo.dashboard.replay import ReplayApp, timing_tally
from testudo.dashboard.timing import TimingTally, render_timing
from testudo.frontend.cli import main
from testudo.model.messages import AgentStep, PacketFate
from testudo.model.scenario import load_scenario, parse_scenario

MS = 1_000_000  # ns


def wedge_text(extra: str = "", *, dt: float | None = None) -> str:
    """formation-wedge in real time (dt 0.1 s unless given), with extra attack tables."""
    text = load_scenario("formation-wedge").text.replace("[run]\n", '[run]\nmode = "realtime"\n', 1)
    if dt is not None:
        text = re.sub(r"(?m)^dt = .*$", f"dt = {dt}", text, count=1)
    return text + "\n" + extra


def fate(k: int, sender: int, receiver: int, what: str) -> PacketFate:
    arrival = None if what in ("dropped", "held") else k * 2 * MS + (3 if what == "late" else 0)
    return PacketFate(k, sender, receiver, what, k * 2 * MS, k * 2 * MS + MS, "monotonic",
                      arrival_ns=arrival)  # fmt: skip


def agent_step(k: int, agent: int, *, missed: bool = False, overrun: bool = False) -> AgentStep:
    tick = 7 * MS + k * 2 * MS  # a period of 2 ms: dt = 100 ms run at --speed 50
    begin = None if missed else tick + MS * agent // 2
    return AgentStep(k, agent, tick, "monotonic", begin_ns=begin,
                     end_ns=None if missed else begin, missed=missed, overrun=overrun)  # fmt: skip


def hand_fed() -> tuple[list[PacketFate], list[AgentStep]]:
    """Ten steps: agent 1 hears 0 (late at odd steps) and 2 (dropped at 3, held at 9); agent 2
    missed steps 4 and 5; agent 3 overran step 7."""
    fates, steps = [], []
    for k in range(10):
        fates.append(fate(k, 0, 1, "late" if k % 2 else "on_time"))
        fates.append(fate(k, 2, 1, {3: "dropped", 9: "held"}.get(k, "on_time")))
        for a in range(7):
            frozen = a == 2 and k in (4, 5)
            steps.append(agent_step(k, a, missed=frozen, overrun=frozen or (a == 3 and k == 7)))
    return fates, steps


def by_hand(fates: list[PacketFate], steps: list[AgentStep], agent: int, lo: int, hi: int):
    """(late, passed, missed, overruns) of `agent` over steps [lo, hi], counted afresh."""
    mine = [f for f in fates if f.receiver == agent and lo <= f.step <= hi]
    late = sum(f.fate in ("late", "held") for f in mine)
    passed = sum(f.fate != "dropped" for f in mine)
    rows = [a for a in steps if a.agent == agent and lo <= a.step <= hi]
    return late, passed, sum(a.missed for a in rows), sum(a.overrun for a in rows)


def test_the_tally_counts_as_a_hand_count_at_every_step() -> None:
    sc = parse_scenario(wedge_text(), "w.toml")
    fates, steps = hand_fed()
    tally = TimingTally(sc, history=10, window=3)
    for m in [*fates, *steps]:
        (tally.on_fate if isinstance(m, PacketFate) else tally.on_step)(m)
    tally.on_fate(fate(1, 0, 9, "late"))  # no agent 9: ignored
    tally.on_step(agent_step(-1, 1))  # no step -1: ignored
    for k in range(10):
        view = tally.view(k)
        assert view.upto == k and view.fates == 2 * (k + 1) and view.agent_steps == 7 * (k + 1)
        for row in view.agents:
            late, passed, missed, overruns = by_hand(fates, steps, row.agent, 0, k)
            assert (row.late, row.packets - row.dropped, row.missed, row.overruns) == (
                late, passed, missed, overruns)  # fmt: skip
            if passed:
                assert row.late_rate == late / passed
            r_late, r_passed, _, _ = by_hand(fates, steps, row.agent, k - 2, k)
            if r_passed:
                assert row.recent_late_rate == r_late / r_passed
    full = tally.view()
    one = full.agents[1]
    assert (one.late, one.dropped, one.packets) == (6, 1, 20)  # 5 late + 1 held of 19 passed
    assert one.late_rate == 6 / 19 and one.recent_late_rate == 3 / 6  # steps 7, 8, 9
    assert full.agents[2].missed == 2 and full.agents[3].overruns == 1
    assert full.agents[0].packets == 0 and math.isnan(full.agents[0].late_rate)
    # the period from the ticks: 2 ms, where dt says 100 ms (the run went 50 times faster)
    assert full.period_ms == pytest.approx(2.0) and full.dt_ms == pytest.approx(100.0)
    assert full.agents[1].wait_ms == pytest.approx(0.5) and full.agents[4].wait_ms == 2.0
    assert full.agents[2].wait_ms == pytest.approx(1.0)  # its missed steps have no begin
    text = render_timing(full)
    assert full.measured_ms == pytest.approx(2.0)  # every process woke on its schedule
    assert (
        "**period** 2 ms by the ticks, 2 ms measured (dt = 100 ms)" in text
        and "clock monotonic" in text
    )
    assert "| 1 | 31.6 % | 50.0 % | 6 / 19 | 0 | 0 | 0.5 |" in text
    assert "| 2 | 0.0 % | 0.0 % | 0 / 0 |" not in text and "| 2 | - | - | - | 2 | 2 | 1 |" in text
    assert "| last 3 steps |" in text


def test_the_measured_period_is_the_slope_of_the_wake_ups() -> None:
    """Processes that wake 0.3 ms later at every step than their schedule keep a period of
    2 ms by the ticks and 2.3 ms measured; the view's window is the last 5 steps."""
    sc = parse_scenario(wedge_text(), "w.toml")
    tally = TimingTally(sc, window=5)
    for k in range(20):
        for a in range(7):
            tick = 7 * MS + k * 2 * MS
            begin = tick + k * 3 * MS // 10 + a * MS
            tally.on_step(AgentStep(k, a, tick, "monotonic", begin_ns=begin, end_ns=begin))
    view = tally.view()
    assert view.period_ms == pytest.approx(2.0) and view.measured_ms == pytest.approx(2.3)
    assert "**period** 2 ms by the ticks, 2.3 ms measured" in render_timing(view)
    assert tally.view(0).measured_ms is None  # one step: no slope yet


def test_the_panel_shows_the_testbeds_own_latency_from_the_stamps() -> None:
    """Trip less hold, p50 and p99 over the stamped packets up to the view's step; none
    without stamps (a virtual record's fates)."""
    sc = parse_scenario(wedge_text(), "w.toml")
    tally = TimingTally(sc)
    trips = []
    for k in range(30):
        hold = 30 * MS if k % 3 == 0 else 0
        trip = (k % 7 + 1) * MS // 4  # 0.25 .. 1.75 ms of the testbed's own
        tally.on_fate(PacketFate(k, 2, 3, "on_time", 0, 10 * MS, "monotonic", trip + hold,
                                 k, 0, 0, hold))  # fmt: skip
        trips.append(trip / MS)
    p50, p99 = tally.view().testbed_ms
    assert (p50, p99) == (pytest.approx(np.percentile(trips, 50)),
                          pytest.approx(np.percentile(trips, 99)))  # fmt: skip
    assert tally.view(9).testbed_ms[1] == pytest.approx(np.percentile(trips[:10], 99))
    assert f"**testbed latency** p50 {p50:.3g} ms, p99 {p99:.3g} ms" in render_timing(tally.view())
    bare = TimingTally(sc)
    bare.on_fate(PacketFate(0, 2, 3, "on_time", 0, 10 * MS, "virtual", MS, 0))
    assert bare.view().testbed_ms is None and "testbed" not in render_timing(bare.view())


def test_a_lockstep_run_says_lockstep_until_timing_records_come() -> None:
    sc = load_scenario("formation-wedge")
    tally = TimingTally(sc)
    view = tally.view()
    assert view.mode == "lockstep" and view.upto == -1
    assert render_timing(view).startswith("**timing** lockstep:")
    tally.on_step(agent_step(0, 1))  # `run --realtime` of a lockstep file
    assert tally.view().mode == "realtime" and tally.view().period_ms is None
    rt = TimingTally(parse_scenario(wedge_text(), "w.toml"))
    assert render_timing(rt.view()).endswith("no fates or agent steps yet")
    assert rt.view(period_ms=20.0).period_ms == 20.0  # the record's own, until ticks come


def test_a_ring_shorter_than_the_run_keeps_the_totals() -> None:
    sc = parse_scenario(wedge_text(), "w.toml")
    fates, steps = hand_fed()
    tally = TimingTally(sc, history=4, window=3)
    for f in fates:
        tally.on_fate(f)
    for a in steps:
        tally.on_step(a)
    row = tally.view().agents[1]
    assert (row.late, row.packets, row.recent_late_rate) == (6, 20, 3 / 6)
    assert tally.view().agents[2].missed == 2


def mcap_counts(path) -> tuple[Counter, Counter]:
    """Straight from the file: (receiver, step, fate) and (agent, step, missed/overrun)."""
    fates, steps = Counter(), Counter()
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            parts = channel.topic.split("/")
            if len(parts) == 5 and parts[2] == "agent" and parts[4] in ("fate", "timing"):
                m = json.loads(message.data)
                if parts[4] == "fate":
                    fates[(m["receiver"], m["step"], m["fate"])] += 1
                else:
                    steps[(m["agent"], m["step"], "missed")] += m.get("missed", False)
                    steps[(m["agent"], m["step"], "overrun")] += m.get("overrun", False)
    return fates, steps


LATENCY_AND_STALL = """
[[attack.latency]]
targets = [3]
ms = 30
[[attack.stall]]
agent = 2
step = 40
ms = 500
"""


def test_the_replays_timing_panel_is_the_records_own_count(tmp_path, capsys) -> None:
    src = tmp_path / "wedge-rt.toml"
    src.write_text(wedge_text(LATENCY_AND_STALL, dt=0.02))
    out = tmp_path / "rt.mcap"
    assert main(["simulate", str(src), "--realtime", "--steps", "100", "--record", str(out)]) == 0
    capsys.readouterr()
    fates, steps = mcap_counts(out)
    run = read_run(out)
    tally, period = timing_tally(run)
    assert period == 20.0
    report = {a["agent"]: a for a in timing_report(run)["per_agent"]}

    def expected(agent: int, k: int) -> tuple[int, int, int, int]:
        late = sum(n for (r, s, f), n in fates.items() if r == agent and s <= k
                   and f in ("late", "held"))  # fmt: skip
        passed = sum(n for (r, s, f), n in fates.items() if r == agent and s <= k
                     and f != "dropped")  # fmt: skip
        missed = sum(n for (a, s, w), n in steps.items() if a == agent and s <= k
                     and w == "missed")  # fmt: skip
        over = sum(n for (a, s, w), n in steps.items() if a == agent and s <= k
                   and w == "overrun")  # fmt: skip
        return late, passed, missed, over

    for k in (0, 39, 50, 64, 99):
        for row in tally.view(k, period_ms=period).agents:
            assert (row.late, row.packets - row.dropped, row.missed, row.overruns) == expected(
                row.agent, k), (k, row)  # fmt: skip
    last = tally.view(period_ms=period)
    # the latency: receiver 3's every packet late; the stall: agent 2 misses 25 steps
    three = last.agents[3]
    assert three.late == three.packets - three.dropped > 0 and three.late_rate == 1.0
    assert last.agents[2].missed == last.agents[2].overruns == 25 == report[2]["missed_steps"]
    assert all(last.agents[a].late == 0 for a in (1, 2, 4, 5, 6))
    assert last.period_ms == pytest.approx(20.0)
    with ReplayApp([run], port=0) as app:
        for k in (50, 99):
            app.step.value = k
            assert app.wait_drawn(app.version, 10.0)
            text = app.timing_panel.content
            assert text == render_timing(tally.view(k, period_ms=period))
            late, passed, missed, over = expected(2, k)
            assert f"| 2 | 0.0 % | 0.0 % | 0 / {passed} | {over} | {missed} |" in text
            late, passed, _, _ = expected(3, k)
            assert f"| 3 | 100.0 % | 100.0 % | {late} / {passed} | 0 | 0 |" in text
        assert f"up to step 99: {sum(fates.values())} packet fates, 700 agent steps" in text


def test_the_replay_of_a_lockstep_record_says_lockstep(tmp_path, capsys) -> None:
    out = tmp_path / "l.mcap"
    assert main(["simulate", "formation-wedge", "--steps", "5", "--record", str(out)]) == 0
    capsys.readouterr()
    with ReplayApp([read_run(out)], port=0) as app:
        assert app.wait_drawn(app.version, 10.0)
        assert app.timing_panel.content.startswith("**timing** lockstep:")
