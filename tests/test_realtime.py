"""Real-time mode, transport-free: the config keys, the timing model, the fates record, its
replay (simulate --fates) and the timing analysis (docs/realtime.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import re

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from testudo.agents.delivery import Links
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.realtime import run_realtime
from testudo.agents.simulate import run_once
from testudo.agents.timing import (
    LatencyDraw,
    ReceiverTiming,
    Timing,
    judge,
    missed_steps,
)
from testudo.agents.timing_record import RecordedTiming, fate_problems
from testudo.analysis.hops import HOPS, hops_report, packet_hops
from testudo.analysis.metrics import analyse, compare_table
from testudo.analysis.reader import read_run
from testudo.analysis.report import timing_rows
from testudo.analysis.timing import (
    first_difference,
    measured_network,
    recorded_timing,
    step_lines,
    timing_report,
)
from testudo.dashboard.replay import ReplayApp
from testudo.frontend.cli import main
from testudo.frontend.realtime_summary import resolution_warning, summary_line
from testudo.frontend.run_summary import RecordCounts
from testudo.logformat import names
from testudo.logformat.tally import RecordTally
from testudo.model.messages import AgentStep, PacketFate
from testudo.model.scenario import ScenarioError, load_scenario, parse_scenario
from testudo.network.simulated import record_realtime, record_run

# Two scalar agents: the leader drifts (A = 1.05, u_0 = 0.2), the follower hears only it. An
# output delay of one step (h1 = h2 = 0 trips precision_horizon on a scalar system, a bug of
# its own); B_bar = B since h1 = 0.
PAIR = """
[run]
steps = 30
dt = 0.1
seed = 3
mode = "realtime"
late = "{late}"
[dynamics]
A = [[1.05]]
B = [[1.0]]
C = [[1.0]]
output_delay = 1
Q = [[1e-4]]
R = [[1e-2]]
[leader]
x0 = [1.0]
input = 0.2
[[followers]]
x0 = [0.0]
gain = [[0.5]]
offset = [0.0]
[topology]
edges = [[0, 1]]
[[attack.latency]]
ms = {ms}
"""


def _wedge(text_after_run: str = "", *, run: dict | None = None, steps: int = 120):
    """formation-wedge in real time, with extra [run] keys and attack tables."""
    text = load_scenario("formation-wedge").text
    keys = {"mode": '"realtime"', **(run or {})}
    for key, value in keys.items():
        line = re.compile(rf"^{key} = .*$", re.M)
        if line.search(text):
            text = line.sub(f"{key} = {value}", text, count=1)
        else:
            text = text.replace("[run]\n", f"[run]\n{key} = {value}\n", 1)
    text += "\n" + text_after_run
    return parse_scenario(text, "wedge-rt.toml").with_overrides(steps=steps)


def _bad(extra: str, *, run: str = 'mode = "realtime"') -> str:
    return PAIR.format(late="drop", ms=30).replace('mode = "realtime"', run) + extra


# --- config at the edge ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (_bad("", run="deadline = 0"), r"^x\.toml: run\.deadline: Input should be greater than 0"),
        (_bad("", run="deadline = 1.5"), r"^x\.toml: run\.deadline: .*less than or equal to 1"),
        (
            PAIR.format(late="drop", ms=30).replace("dt = 0.1", "dt = 1e308"),
            r"^x\.toml: run\.dt: a real-time run spans steps x dt = inf s, more than 1e\+09 s",
        ),
        (PAIR.format(late="keep", ms=30), r"^x\.toml: run\.late: .*'drop', 'use'"),
        (_bad('distribution = "gamma"\n'), r"^x\.toml: attack\.latency\.0\.distribution: "),
        (
            _bad("").replace("ms = 30", 'distribution = "uniform"'),
            r"^x\.toml: attack\.latency\[0\]\.max_ms: uniform latency needs max_ms, not mean_ms$",
        ),
        (
            _bad("").replace("ms = 30", 'distribution = "lognormal"\nmax_ms = 3'),
            r"^x\.toml: attack\.latency\[0\]\.mean_ms: lognormal latency needs mean_ms, not max",
        ),
        (
            _bad("[[attack.stall]]\nagent = 9\nstep = 1\nms = 10\n"),
            r"^x\.toml: attack\.stall\[0\]\.agent: 9 is not an agent id \(0\.\.1\)",
        ),
        (
            _bad("", run='mode = "lockstep"'),
            r'^x\.toml: attack\.latency: a real-time fault; it needs run\.mode = "realtime"',
        ),
        (
            _bad("", run="").replace(
                "[[attack.latency]]\nms = 30", "[[attack.stall]]\nagent = 1\nstep = 1\nms = 10"
            ),
            r'^x\.toml: attack\.stall: a real-time fault; it needs run\.mode = "realtime"',
        ),
    ],
)
def test_bad_timing_keys_are_one_line_naming_file_and_key(text: str, match: str) -> None:
    with pytest.raises(ScenarioError, match=match) as info:
        parse_scenario(text, "x.toml")
    assert "\n" not in str(info.value)


def test_realtime_on_the_command_line_is_the_files_mode(tmp_path, capsys) -> None:
    """`--realtime` is applied before the file is validated: a lockstep file's latency is
    taken, its text kept; `simulate FILE --realtime --record` then `--fates` replays it."""
    text = _bad("", run='mode = "lockstep"')
    with pytest.raises(ScenarioError, match=r"attack\.latency: a real-time fault"):
        parse_scenario(text, "x.toml")
    sc = parse_scenario(text, "x.toml", realtime=True)
    assert sc.run.realtime and sc.text == text and sc.attack.latency[0].ms == 30
    path, rec = tmp_path / "lock.toml", tmp_path / "lock.mcap"
    path.write_text(text)
    assert main(["simulate", str(path), "--json"]) == 2  # lockstep: refused, one line
    assert "attack.latency: a real-time fault" in capsys.readouterr().err
    assert main(["simulate", str(path), "--realtime", "--record", str(rec), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert read_run(rec).scenario.run.realtime  # the record's lockstep text, read in real time
    assert main(["simulate", str(path), "--fates", str(rec), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["fates_replay"] == "the record's states, bit for bit"
    assert again["ms_consensus_error"] == first["ms_consensus_error"]


def test_the_cli_refuses_a_bad_deadline_with_exit_2(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(_bad("", run="deadline = 2"))
    assert main(["simulate", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"testudo: error: {bad}: run.deadline: ")


def test_run_defaults_and_frozen_configs() -> None:
    sc = load_scenario("formation-wedge")
    assert (sc.run.mode, sc.run.deadline, sc.run.late) == ("lockstep", 0.5, "drop")
    rt = parse_scenario(PAIR.format(late="use", ms=70), "p.toml")
    (lat,) = rt.attack.latency
    assert (lat.distribution, lat.ms, lat.edges) == ("fixed", 70.0, ((0, 1),))
    with pytest.raises(dataclasses.FrozenInstanceError):
        rt.run.deadline = 0.9  # type: ignore[misc]


# --- the timing model --------------------------------------------------------------------------


def test_judge_and_the_stall_window() -> None:
    assert judge(10, 10) == "on_time" and judge(11, 10) == "late"
    assert judge(None, 10) == "held" and judge(5, 10, dropped=True) == "dropped"
    sc = _wedge("[[attack.stall]]\nagent = 2\nstep = 40\nms = 500\n", run={"dt": 0.02})
    missed = missed_steps(sc)
    assert sorted(missed) == list(range(40, 65))  # 500 ms / 20 ms = 25 ticks
    assert all(v == {2} for v in missed.values())
    t = Timing.of(sc)
    assert (t.period_ns, t.deadline_ns, t.tick(3), t.deadline(3)) == (
        20_000_000, 10_000_000, 60_000_000, 70_000_000)  # fmt: skip


@pytest.mark.parametrize(
    ("table", "mean", "top"),
    [
        ('distribution = "uniform"\nmax_ms = 8', 4.0, 8.0),
        ('distribution = "exponential"\nmean_ms = 3', 3.0, math.inf),
        ('distribution = "lognormal"\nmean_ms = 5\nsigma = 0.4', 5.0, math.inf),
    ],
)
def test_latency_draws_have_their_closed_form_mean(table: str, mean: float, top: float) -> None:
    sc = _wedge(f"[[attack.latency]]\ntargets = [1]\n{table}\n")
    draw = LatencyDraw(sc)
    edge, *_ = ins = [j for j, (_, r) in enumerate(Links.of(sc).pairs) if r == 1]
    got = np.array([draw.ms(k)[edge] for k in range(4000)])
    se = got.std() / np.sqrt(got.size)
    assert abs(got.mean() - mean) < 4 * se
    assert got.min() >= 0 and got.max() <= top
    others = ~np.isin(np.arange(len(sc.edges)), ins)
    assert np.all(np.array([draw.ms(k) for k in range(5)])[:, others] == 0)


def test_zero_latency_real_time_is_lockstep_bit_for_bit() -> None:
    """Without a latency or a stall every packet is on time: the lockstep loop's states."""
    sc = load_scenario("formation-wedge").with_overrides(steps=80)  # Bernoulli DoS on
    a, b = run_once(sc), run_realtime(sc.as_realtime())
    for name in ("x", "z", "x_hat", "u", "attacked", "sent", "dropped"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# --- the fates record and its replay -----------------------------------------------------------


def _replayed(sc, path):
    rec = read_run(path)
    tr = run_realtime(sc.with_overrides(steps=rec.steps), recorded_timing(rec))
    return rec, tr


@pytest.mark.parametrize("late", ["drop", "use"])
def test_a_real_time_record_replays_bit_for_bit(tmp_path, late: str) -> None:
    sc = _wedge(
        '[[attack.latency]]\ntargets = [2, 4]\ndistribution = "lognormal"\nmean_ms = 6\n'
        '[[attack.latency]]\nsenders = [1]\ndistribution = "uniform"\nmax_ms = 25\n'
        "[[attack.stall]]\nagent = 3\nstep = 30\nms = 120\n"
        "[[attack.inject]]\ntargets = [5]\nvalue = [0.2, 0.0, 0.0, 0.0]\nstart = 10\n",
        run={"dt": 0.02, "late": f'"{late}"'},
    )
    path = tmp_path / "rt.mcap"
    live = record_realtime(sc, path)
    rec, again = _replayed(sc, path)
    for name in ("x", "z", "x_hat", "u"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(live, name))
        np.testing.assert_array_equal(getattr(again, name), getattr(live, name))
    t = timing_report(rec)
    assert t["record_problems"] == 0  # the record as read back passes the conformance check
    assert t["late_rate"] > 0.05  # the latencies made packets late: a real replay
    stalled = {a["agent"]: a for a in t["per_agent"]}
    assert stalled[3]["missed_steps"] == 6  # 120 ms / 20 ms
    assert all(a["steps_recorded"] == sc.run.steps for a in t["per_agent"])
    # the replay takes the record's fates, not its own draws: under another seed the same
    # fates, with other noise (had it drawn its own attack, the drops would differ too)
    other = run_realtime(dataclasses.replace(sc, run=dataclasses.replace(sc.run, seed=99)),
                         recorded_timing(rec))  # fmt: skip
    assert not np.array_equal(other.x, live.x)
    assert first_difference(rec, again) is None
    assert first_difference(rec, other) == "x of agent 0 differs from step 1 on"  # w(0)


def test_simulate_fates_cli_reproduces_the_record(tmp_path, capsys) -> None:
    src = tmp_path / "s.toml"
    src.write_text(PAIR.format(late="use", ms=70) + "[[attack.stall]]\nagent = 0\nstep = 5\n"
                   "ms = 250\n")  # fmt: skip
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert main(["simulate", str(src), "--record", str(first)]) == 0
    capsys.readouterr()
    assert main(["simulate", str(src), "--fates", str(first), "--record", str(second)]) == 0
    assert f"replay of {first}: the record's states, bit for bit" in capsys.readouterr().out
    a, b = read_run(first), read_run(second)
    for name in ("x", "z", "x_hat", "u", "packet_x_hat"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    lock = tmp_path / "lock.mcap"
    record_run(load_scenario("formation-wedge").with_overrides(steps=5), lock)
    capsys.readouterr()
    assert main(["simulate", "formation-wedge", "--fates", str(lock)]) == 2
    assert "is a lockstep record: it has no fates" in capsys.readouterr().err


@pytest.mark.parametrize(("ms", "age"), [(70, 1), (170, 2)])
def test_late_use_is_an_older_packet_predicted_by_its_age(tmp_path, ms: int, age: int) -> None:
    """Hand-computed: with a latency of `ms` at a 100 ms period and deadline 0.5 the leader's
    packet of step k - age is the newest in the follower's inbox at step k, so (7) gives
    x*_0(k) = A^age x^_0(k-age|k-age) + sum_{t<age} A^t B u_0 and (9)
    u_1(k) = G b (x*_0(k) - x^_1(k|k)) + u_0."""
    sc = parse_scenario(PAIR.format(late="use", ms=ms), "p.toml")
    path = tmp_path / "p.mcap"
    record_realtime(sc, path)
    rec = read_run(path)
    A, Bu0, G, u0 = 1.05, 0.2, 0.5, 0.2
    k = np.arange(age + 1, sc.run.steps)
    x_star = A**age * rec.packet_x_hat[k - age, 0, 0] + sum(A**t for t in range(age)) * Bu0
    expected = G * (x_star - rec.x_hat[k, 1, 0]) + u0
    np.testing.assert_allclose(rec.u[k, 1, 0], expected, rtol=1e-12, atol=1e-15)
    fates = [f for f in read_run(path).fates if f.receiver == 1 and f.step < sc.run.steps - age]
    assert {f.fate for f in fates} == {"late"}
    assert all(f.used == f.step + age for f in fates)
    assert all(f.arrival_ns - f.sent_ns == ms * 1_000_000 for f in fates)


def test_late_drop_never_uses_a_late_packet(tmp_path) -> None:
    sc = parse_scenario(PAIR.format(late="drop", ms=70), "p.toml")
    record_realtime(sc, tmp_path / "p.mcap")
    rec = read_run(tmp_path / "p.mcap")
    assert {f.used for f in rec.fates if f.receiver == 1} == {None}
    # never heard: the follower's input is u_0 minus its own feedback, (9) without neighbours
    assert not np.any(np.isnan(rec.u))


# --- the cases and the analysis --------------------------------------------------------


@pytest.mark.slow
def test_latency_on_one_followers_in_links_makes_them_all_late(tmp_path) -> None:
    sc = _wedge("[[attack.latency]]\ntargets = [3]\nms = 30\n",
                run={"dt": 0.02, "late": '"drop"'}, steps=100)  # fmt: skip
    path = tmp_path / "lat.mcap"
    record_realtime(sc, path)
    m = analyse(read_run(path))
    t = m["timing"]
    assert (t["mode"], t["period_ms"], t["deadline"], t["late"]) == ("realtime", 20.0, 0.5,
                                                                      "drop")  # fmt: skip
    for link in t["per_link"]:
        if link["receiver"] == 3:
            assert link["late_rate"] == 1.0 and link["latency_ms_p99"] == pytest.approx(30.0)
        else:
            assert link["late_rate"] < 0.05
    r3 = next(r for r in t["per_receiver"] if r["receiver"] == 3)
    assert r3["longest_burst"] == 100 and r3["bound_exceeded"] and r3["burst_bound"] == 3
    assert "Theorem 1 assumes bursts of at most d = 3; receiver 3 saw 100" in t["sentences"][0]
    net = measured_network(read_run(path))
    assert (net.longest_burst, net.worst_receiver, net.bound_exceeded) == (100, 3, True)


@pytest.mark.slow
def test_a_stall_of_500_ms_at_20_ms(tmp_path) -> None:
    sc = _wedge("[[attack.stall]]\nagent = 2\nstep = 40\nms = 500\n",
                run={"dt": 0.02}, steps=120)  # fmt: skip
    path = tmp_path / "stall.mcap"
    live = record_realtime(sc, path)
    rec = read_run(path)
    t = timing_report(rec)
    per = {a["agent"]: a for a in t["per_agent"]}
    assert per[2]["missed_steps"] == 25 and per[2]["overruns"] == 25
    for a, row in per.items():
        assert row["steps_recorded"] == 120  # every step of every agent is on the record
        if a != 2:
            assert row["overruns"] / 120 < 0.05
    # its receivers miss its packets over the 25 steps, then hear it again
    for link in t["per_link"]:
        if link["sender"] == 2:
            assert link["missing"] == 25
    fates = (
        [f for f in rec.fates if f.receiver == 3]
        if any(e.sender == 2 and e.receiver == 3 for e in sc.edges)
        else []
    )
    got = sorted({f.step for f in fates if f.sender == 2})
    assert not fates or got == [k for k in range(120) if not 40 <= k < 65]
    # the held input: u(k) = u(39) over the stall, and the agent catches up after it
    np.testing.assert_array_equal(rec.u[40:65, 2], np.repeat(rec.u[39:40, 2], 25, axis=0))
    assert not np.array_equal(rec.u[65, 2], rec.u[39, 2])
    _, again = _replayed(sc, path)
    np.testing.assert_array_equal(again.x, live.x)
    np.testing.assert_array_equal(again.u, live.u)


def test_a_lockstep_run_has_timing_of_mode_lockstep(tmp_path) -> None:
    sc = load_scenario("formation-wedge").with_overrides(steps=60)
    record_run(sc, tmp_path / "l.mcap")
    t = timing_report(read_run(tmp_path / "l.mcap"))
    assert (t["mode"], t["late_rate"], t["deadline"]) == ("lockstep", 0.0, None)
    assert all(p["latency_ms_p50"] is None for p in t["per_link"])
    rec = read_run(tmp_path / "l.mcap")
    for r in t["per_receiver"]:
        i = r["receiver"]
        assert r["loss_rate"] == pytest.approx(rec.attacked[:, i].mean())  # receiver scope
    assert re.match(r"(Theorem 1 assumes|every receiver's bursts)", t["sentences"][0])
    assert (t["per_hop"], t["testbed_latency_ms_p50"], t["cpu_ms_per_step"]) == (None,) * 3


def test_a_record_without_stamps_has_null_hops(tmp_path, capsys) -> None:
    """A virtual record (no transport: no stamps, as an older process record): `per_hop`
    names the hops with null figures, never a traceback; a stamped fate splits exactly."""
    record_realtime(_wedge(steps=20), tmp_path / "v.mcap")
    assert main(["analyze", str(tmp_path / "v.mcap"), "--json"]) == 0
    t = json.loads(capsys.readouterr().out)["timing"]
    assert [h["hop"] for h in t["per_hop"]] == list(HOPS)
    assert {v for h in t["per_hop"] for k, v in h.items() if k != "hop"} == {None}
    assert (t["testbed_latency_ms_p50"], t["testbed_latency_ms_p99"]) == (None, None)
    assert t["cpu_ms_per_step"] is None
    assert [r[0] for r in timing_rows({"timing": t})][:3] == ["mode", "late rate", ""]  # no hops
    f = PacketFate(4, 2, 3, "late", 100, 150, "monotonic", 190, 5, 110, 160, 30)
    h = packet_hops(f, {(3, 5): 200})
    assert (h.sender_to_proxy, h.proxy, h.hold, h.proxy_to_receiver, h.receiver_wait) == (
        10, 20, 30, 30, 10)  # fmt: skip
    assert (h.trip, h.testbed) == (90, 60)
    steps = [AgentStep(k, a, 0, "monotonic", cpu_ns=(a + 1) * 1_000_000) for k in range(3)
             for a in (1, 2)]  # fmt: skip
    cpu = hops_report([], steps, [[1, 2]])["cpu_ms_per_step"]
    assert cpu == [{"agents": [1, 2], "ms_p50": 2.0, "ms_mean": 2.0, "ms_max": 2.0}]


def test_the_runs_last_line_and_its_resolution_warning() -> None:
    """The line: the testbed's p50 / p99 (trip less hold), the late rate, the overruns (not
    the missed steps among them); the warning once an attack or the window is under 2 x p99."""
    fates = [PacketFate(k, 2, 3, "on_time", 0, 10, "monotonic", 1_000_000 * k,
                        k, 0, 0, 0) for k in range(1, 5)]  # fmt: skip
    fates.append(PacketFate(5, 2, 3, "late", 0, 10, "monotonic", 35_000_000, 5, 0, 0,
                            30_000_000))  # fmt: skip
    steps = [AgentStep(0, 1, 0, "monotonic", overrun=True),
             AgentStep(1, 1, 0, "monotonic", missed=True, overrun=True)]  # fmt: skip
    tally = RecordTally("r", 4)
    for f in fates:
        tally.feed(names.packet_fate("r", 3), msgspec.json.encode(f))
    for a in steps:
        tally.feed(names.agent_step("r", 1), msgspec.json.encode(a))
    p50, p99 = (tally.latency.quantile_ms(q) for q in (50, 99))
    assert p50 == pytest.approx(3.0, rel=0.006)  # ms, the hold left out; bins of 1/64 octave
    assert p99 == pytest.approx(np.percentile([1, 2, 3, 4, 5], 99), rel=0.006)
    counts = RecordCounts(steps=2, messages=0, z_last=np.zeros(0), late_rate=tally.late
                          / tally.passed, missed=tally.missed, period_ms=20.0,
                          overruns=tally.overruns, testbed_ms_p50=p50,
                          testbed_ms_p99=p99)  # fmt: skip
    assert summary_line(counts) == (f"  real time at 20 ms: testbed latency p50 {p50:.3g} ms, "
                                    f"p99 {p99:.3g} ms, late rate 0.200, 1 overruns, "
                                    "1 agent steps missed")  # fmt: skip
    none = dataclasses.replace(counts, testbed_ms_p50=None, testbed_ms_p99=None)
    assert summary_line(none).startswith("  real time at 20 ms: testbed latency p50 n/a")
    sc = _wedge("[[attack.latency]]\ntargets = [3]\nms = 5\n", run={"dt": 0.02})
    assert resolution_warning(sc, 20.0, 2.4) is None  # 5 ms and 10 ms against 4.8
    warned = resolution_warning(sc, 20.0, 2.6)
    assert warned == ("testudo run: warning: latency[0]'s 5 ms under 2 x this run's testbed p99 "
                      "latency (2.6 ms): the testbed's own noise is of the same size")  # fmt: skip
    assert "the deadline window 10 ms and latency[0]'s 5 ms" in resolution_warning(sc, 20.0, 6)
    assert resolution_warning(sc, 20.0, None) is None  # no stamps: nothing to compare


@pytest.mark.slow
def test_analyze_draws_the_latency_and_the_loss_timeline(tmp_path, capsys) -> None:
    sc = _wedge("[[attack.latency]]\ntargets = [3]\nms = 30\n", run={"dt": 0.02}, steps=40)
    record_realtime(sc, tmp_path / "r.mcap")
    record_run(load_scenario("formation-wedge").with_overrides(steps=40), tmp_path / "l.mcap")
    assert main(["analyze", str(tmp_path / "r.mcap"), "--plots", str(tmp_path / "rt")]) == 0
    assert "Theorem 1 assumes bursts of at most d = 3; receiver 3 saw 40" in capsys.readouterr().out
    assert main(["analyze", str(tmp_path / "l.mcap"), "--plots", str(tmp_path / "lock")]) == 0
    for name in ("latency.png", "losses.png"):
        assert (tmp_path / "rt" / name).read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "lock" / "losses.png").exists()
    assert not (tmp_path / "lock" / "latency.png").exists()  # lockstep has no clock


@pytest.mark.slow
def test_check_run_uses_the_networks_own_loss_and_bursts(tmp_path, capsys) -> None:
    src = tmp_path / "s.toml"
    src.write_text(PAIR.format(late="drop", ms=70))
    rec = tmp_path / "r.mcap"
    assert main(["simulate", str(src), "--record", str(rec)]) == 0
    capsys.readouterr()
    assert main(["check", str(src), "--run", str(rec), "--json"]) == 0
    net = json.loads(capsys.readouterr().out)["network"]
    # every packet late and dropped by the rule: a loss rate of 1 over the whole run
    assert (net["loss_rate"], net["longest_burst"], net["mode"]) == (1.0, 30, "realtime")
    assert net["attack_rate_effective"] == pytest.approx(sum(1.0 for _ in range(30)) / 31)
    lock = tmp_path / "l.mcap"
    record_run(load_scenario("formation-wedge").with_overrides(steps=60), lock)
    assert main(["check", "formation-wedge", "--run", str(lock), "--json"]) == 0
    net = json.loads(capsys.readouterr().out)["network"]
    runs = read_run(lock)
    assert net["mode"] == "lockstep"
    assert net["loss_rate"] == pytest.approx(runs.attacked[:, 1:].mean(axis=0).max())


# --- the record's conformance ------------------------------------------------------------------

WEDGE_RT = _wedge("", run={"dt": 0.02}, steps=30)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    max_ms=st.floats(0.5, 60.0),
    deadline=st.sampled_from([0.1, 0.5, 1.0]),
    late=st.sampled_from(["drop", "use"]),
    stall=st.tuples(st.integers(0, 6), st.integers(0, 29), st.floats(1.0, 200.0)),
)
def test_every_virtual_record_is_conformant_and_replays(max_ms, deadline, late, stall) -> None:
    """Any latencies, deadline, late rule and stall: the record passes fate_problems and its
    replay gives its states bit for bit (the body a process driver's record must pass too)."""
    text = WEDGE_RT.text.replace("[run]\n", f'[run]\ndeadline = {deadline}\nlate = "{late}"\n')
    agent, step, ms = stall
    text += f'\n[[attack.latency]]\ndistribution = "uniform"\nmax_ms = {max_ms}\n'
    text += f"[[attack.stall]]\nagent = {agent}\nstep = {step}\nms = {ms}\n"
    sc = parse_scenario(text, "h.toml").with_overrides(steps=30)
    rows: list = []
    live = run_realtime(sc, on_step=rows.append, on_finish=lambda left: rows.append(left))
    fates = [f for r in rows[:-1] for f in r.timing.fates] + list(rows[-1])
    steps = [a for r in rows[:-1] for a in r.timing.agents]
    assert fate_problems(sc, fates, steps, 30) == []
    again = run_realtime(sc, RecordedTiming(fates, steps, 30))
    np.testing.assert_array_equal(again.x, live.x)
    np.testing.assert_array_equal(again.u, live.u)


def test_fate_problems_finds_a_tampered_record() -> None:
    sc = parse_scenario(PAIR.format(late="use", ms=70), "p.toml")
    rows: list = []
    left: list = []
    run_realtime(sc, on_step=rows.append, on_finish=left.extend)
    fates = [f for r in rows for f in r.timing.fates] + left
    steps = [a for r in rows for a in r.timing.agents]
    assert fate_problems(sc, fates, steps, 30) == []
    late = next(f for f in fates if f.step == 3)
    early = msgspec.structs.replace(late, arrival_ns=late.deadline_ns + 500_000_000)
    gone = next(f for f in fates if f.step == 7)
    bad = [early if f is late else f for f in fates if f is not gone]
    lead10 = next(a for a in steps if (a.step, a.agent) == (10, 0))
    got = fate_problems(sc, bad, [a for a in steps if a is not lead10], 30)
    assert got == [
        "agent 0, step 10: no AgentStep record",
        "packet of step 3, 0 -> 1: used at step 4 before it arrived",
        "packet of step 7, 0 -> 1: no fate",
    ]


@pytest.mark.parametrize("late", ["drop", "use"])
def test_receiver_timing_as_a_process_would_drive_it(late: str) -> None:
    """Receiver 1 hears 0 and 2; period 20 ms, deadline 10 ms after the tick; times in ms."""
    ms = 1_000_000
    rt = ReceiverTiming(1, [0, 2], Timing(20 * ms, 10 * ms, late, steps=10), "monotonic")
    rt.arrive(2, 0, 0, 4 * ms)
    rt.arrive(0, 0, 0, 3 * ms)
    assert rt.compute_ns(0) == 4 * ms  # both in: compute at the last arrival
    use, fates = rt.close(0, 4 * ms)
    assert sorted(use) == [(0, 0), (2, 0)] and {f.fate for f in fates} == {"on_time"}
    assert rt.dropped(2, 1, 20 * ms).fate == "dropped"
    rt.arrive(0, 1, 20 * ms, 25 * ms)
    assert rt.compute_ns(1) == 30 * ms  # one dropped: wait for the deadline
    assert rt.close(1, 30 * ms)[0] == ((0, 1),)
    rt.arrive(0, 2, 40 * ms, 55 * ms)  # after its deadline, 50 ms
    rt.arrive(2, 2, 40 * ms, 41 * ms)
    assert rt.compute_ns(2) == 50 * ms
    use, fates = rt.close(2, 50 * ms)
    assert use == ((2, 2),)
    rt.arrive(0, 3, 60 * ms, 61 * ms)
    rt.arrive(2, 3, 60 * ms, 62 * ms)
    use, more = rt.close(3, rt.compute_ns(3))
    fate = next(f for f in (*fates, *more) if (f.sender, f.step) == (0, 2))
    assert (fate.fate, fate.arrival_ns, fate.deadline_ns) == ("late", 55 * ms, 50 * ms)
    if late == "use":  # the late packet joins the next inbox, beside the fresh one
        assert sorted(use) == [(0, 2), (0, 3), (2, 3)] and fate.used == 3
    else:
        assert sorted(use) == [(0, 3), (2, 3)] and fate.used is None
    assert rt.finish() == ()


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--pace", "20"], "--pace: not in a real-time run"),
        (["--restart"], "--restart: not in a real-time run"),
        (["--speed", "0"], "--speed: must be positive, got 0"),
    ],
)
def test_run_refuses_what_a_real_time_run_cannot_do_in_one_line(tmp_path, capsys, args,
                                                                 match) -> None:  # fmt: skip
    src = tmp_path / "s.toml"
    src.write_text(PAIR.format(late="drop", ms=5))
    out = tmp_path / "o"
    assert main(["run", str(src), "--no-dashboard", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"testudo: error: {match}" + err[0].split(match, 1)[1]]
    assert not (out / "run.mcap").exists()


def test_run_refuses_speed_in_lockstep(tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert main(["run", "formation-wedge", "--speed", "5", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        'testudo: error: --speed: only in real time (--realtime or run.mode = "realtime")'
    )


def test_latency_reach_by_links_and_by_senders() -> None:
    base = PAIR.format(late="drop", ms=5).split("[[attack.latency]]")[0]
    third = "[[followers]]\nx0 = [0.5]\ngain = [[0.5]]\n"
    three = base.replace("[topology]\nedges = [[0, 1]]",
                         third + "[topology]\nedges = [[0, 1], [0, 2], [1, 2]]")  # fmt: skip
    links = parse_scenario(three + '[[attack.latency]]\nscope = "link"\nlinks = [[1, 2]]\nms = 4\n')
    assert links.attack.latency[0].edges == ((1, 2),)
    senders = parse_scenario(three + "[[attack.latency]]\nsenders = [0]\nms = 4\n")
    assert senders.attack.latency[0].edges == ((0, 1), (0, 2))
    with pytest.raises(
        ScenarioError, match=r"attack\.latency\[0\]\.links: \[2, 1\] is not an edge"
    ):
        parse_scenario(three + '[[attack.latency]]\nscope = "link"\nlinks = [[2, 1]]\nms = 4\n')


def test_simulate_realtime_runs_are_the_loops_runs(tmp_path, capsys) -> None:
    sc = _wedge("[[attack.latency]]\ntargets = [2]\nms = 15\n", run={"dt": 0.02}, steps=40)
    src = tmp_path / "w.toml"
    src.write_text(sc.text)
    assert main(["simulate", str(src), "--steps", "40", "--runs", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["engine"], out["mode"], out["late"], out["runs"]) == ("realtime", "realtime",
                                                                      "drop", 2)  # fmt: skip
    ms = [consensus_error(run_realtime(sc, run=r).z, offsets_of(sc)) for r in range(2)]
    assert not np.array_equal(ms[0], ms[1])  # independent noise and attacks per run
    np.testing.assert_array_equal(out["ms_consensus_error"], np.mean(ms, axis=0))


def test_the_replay_says_which_packets_were_late_and_who_missed(tmp_path) -> None:
    sc = parse_scenario(PAIR.format(late="use", ms=70) + "[[attack.stall]]\nagent = 1\n"
                        "step = 10\nms = 250\n", "p.toml")  # fmt: skip
    record_realtime(sc, tmp_path / "p.mcap")
    run = read_run(tmp_path / "p.mcap")
    lines = step_lines(run)
    assert lines[3] == "**timing at step 3**: late 0→1 (used at 4)"
    # agent 1 is frozen at steps 10-12: the leader's packets of 9-12 wait for step 13
    assert lines[10] == "**timing at step 10**: late 0→1 (used at 13); missed by agent 1"
    assert lines[13] == "**timing at step 13**: late 0→1 (used at 14)"
    record_run(load_scenario("formation-wedge").with_overrides(steps=5), tmp_path / "l.mcap")
    assert step_lines(read_run(tmp_path / "l.mcap")) == [""] * 5
    with ReplayApp([run], port=0) as app:
        app.step.value = 10
        assert app.wait_drawn(app.version, 10.0)
        assert lines[10] in app.status.content


FUZZ_BASE = _wedge(
    '[[attack.latency]]\ntargets = [2]\ndistribution = "lognormal"\nmean_ms = 6\n'
    "sigma = 0.5\n[[attack.latency]]\nsenders = [1]\nms = 12\nstart = 3\n"
    "[[attack.stall]]\nagent = 3\nstep = 1\nms = 40\n",
    run={"dt": 0.02, "deadline": 0.5, "late": '"use"'},
).text
TIMING_NUMBER = re.compile(r"(?m)^(dt|deadline|mean_ms|sigma|ms|start|step|agent) = (\S+)$")
ODD = ["0", "-1", "1e308", "1e-320", "nan", "inf", "-inf", '"x"', "[1]", "true", "2", "0.5",
       "99999999999999999999", "1e9", "3.0e5"]  # fmt: skip


@settings(max_examples=40, derandomize=True, database=None, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(st.data())
def test_odd_timing_values_load_and_run_or_fail_in_one_line(tmp_path_factory, data) -> None:
    text = FUZZ_BASE
    spots = list(TIMING_NUMBER.finditer(text))
    for _ in range(data.draw(st.integers(1, 2))):
        m = spots[data.draw(st.integers(0, len(spots) - 1))]
        text = text[: m.start(2)] + data.draw(st.sampled_from(ODD)) + text[m.end(2) :]
        spots = list(TIMING_NUMBER.finditer(text))
    path = tmp_path_factory.mktemp("fuzz") / "fuzz.toml"
    path.write_text(text)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["simulate", str(path), "--steps", "3", "--json"])
    if rc == 0:
        assert json.loads(out.getvalue())["mode"] == "realtime"
    else:
        lines = err.getvalue().strip().splitlines()
        assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"testudo: error: {path}: ")


def test_compare_puts_the_late_rules_side_by_side(tmp_path) -> None:
    rows = {}
    for late in ("drop", "use"):
        sc = _wedge("[[attack.latency]]\ntargets = [3]\nms = 12\n",
                    run={"dt": 0.02, "late": f'"{late}"'}, steps=50)  # fmt: skip
        record_realtime(sc, tmp_path / f"{late}.mcap")
        rows[late] = analyse(read_run(tmp_path / f"{late}.mcap"))
    table = dict(compare_table([rows["drop"], rows["use"]]))
    assert table["timing"] == ["realtime", "realtime"] and table["late rule"] == ["drop", "use"]
    assert table["late rate"][0] == table["late rate"][1] > 0  # the same packets were late
    assert table["longest loss burst (attack plus late)"] == [50, 50]
