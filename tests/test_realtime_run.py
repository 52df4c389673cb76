"""`testudo run --realtime`: wall-clock runs over Zenoh processes (docs/realtime.md).

Each test runs formation-wedge for a few dozen steps at a 20 ms period (50 Hz) as real
processes, then checks the record against the timing model (fate_problems: every step of every
agent, every packet's fate) and replays its fates in process (testudo.agents.realtime with
the record's RecordedTiming): the states must be the run's bit for bit. The tests check the
mechanism, never the machine's speed (the figures are `testudo bench`'s): a packet the
proxy held past its deadline is a late fate on exactly the attacked links, a stall misses
its steps, a record replays. Their periods and margins hold on a loaded 2-core host: no
late-rate bound on links that no attack slows. Waits are on events with deadlines; the one
timed wait is the length of a SIGSTOP itself.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
from conftest import ROOT
from test_runtime import cli, leftovers

from testudo.agents.delivery import Links
from testudo.agents.realtime import run_realtime
from testudo.agents.timing import LatencyDraw, start_on_my_clock
from testudo.agents.timing_record import fate_problems
from testudo.analysis.hops import HOPS, packet_hops
from testudo.analysis.metrics import analyse
from testudo.analysis.reader import read_run
from testudo.analysis.report import timing_rows
from testudo.analysis.timing import fates_of, measured_network, recorded_timing, timing_report
from testudo.api.simulate import simulate
from testudo.frontend.realtime_summary import resolution_warning
from testudo.frontend.run_processes import REALTIME_FIFO, role_env
from testudo.logformat import names
from testudo.model.errors import CommandError
from testudo.model.messages import (
    AgentStep,
    Applied,
    Stall,
    SwitchModel,
    TuneModel,
    decode,
    encode,
)
from testudo.model.scenario import ScenarioError, load_scenario, parse_scenario
from testudo.network.role import (
    PARENT_ENV,
    POLICY_ENV,
    PRIORITY_ENV,
    REALTIME_SWITCH_S,
    open_client,
    take_priority,
)
from testudo.network.session import REALTIME_RUNTIME, RUNTIME_ENV, Endpoints, free_port

pytestmark = pytest.mark.zenoh

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"
STEPS = 60
STALL_STEPS = 25  # a 500 ms stall at a 20 ms period: the ticks in [t_k, t_k + 500 ms)
SLACK_STEPS = 15  # what a loaded host may add to a stall (a late wake-up, the catch-up)
STALL_RUN = STEPS + 60  # steps of a stall test: room for a stall that lands late
PERIOD_MS = 20


def wedge_text(extra: str = "", *, late: str = "drop") -> str:
    """formation-wedge in real time at 20 ms, with extra attack tables."""
    keys = f'dt = 0.02\nmode = "realtime"\nlate = "{late}"'
    return re.sub(r"^dt = .*$", keys, WEDGE.read_text(), count=1, flags=re.M) + "\n" + extra


def wedge_file(tmp_path, extra: str = "", *, late: str = "drop"):
    path = tmp_path / "wedge-rt.toml"
    path.write_text(wedge_text(extra, late=late))
    return path


def start(tmp_path, scenario, *args: str, steps: int = STEPS, port: int | None = None):
    run_id = f"rt{os.getpid()}{free_port()}"
    extra = ["--no-auth", "--port", str(port)] if port else []
    proc = subprocess.Popen(
        cli("run", str(scenario), "--steps", str(steps), "--out", str(tmp_path / "run"),
            "--run-id", run_id, "--no-dashboard", "--quiet", *extra, *args),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    return proc, run_id


def done(proc, run_id, *, both: bool = False):
    """The run's stderr once it ended well (`both`: its stdout and stderr)."""
    try:
        out, err = (b.decode() for b in proc.communicate(timeout=180))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == 0, out + err
    assert leftovers(run_id) == []
    return (out, err) if both else err


def hop_checks(fates, steps, t) -> None:
    """Every packet that arrived has its stamps, in their order on the host's one clock; its
    hops add up to its trip; the report's per_hop figures are the stamps' percentiles."""
    begin = {(a.agent, a.step): a.begin_ns for a in steps}
    got: dict[str, list[int]] = {"sender_to_proxy": [], "proxy": [], "proxy_to_receiver": [],
                                 "receiver_wait": []}  # fmt: skip
    testbed = []
    for f in (f for f in fates if f.arrival_ns is not None):
        assert None not in (f.proxy_in_ns, f.proxy_out_ns, f.hold_ns), f
        hops = [f.proxy_in_ns - f.sent_ns, f.proxy_out_ns - f.proxy_in_ns - f.hold_ns,
                f.hold_ns, f.arrival_ns - f.proxy_out_ns]  # fmt: skip
        assert min(hops) >= 0, f  # put, receipt, put on, receipt: in this order
        assert sum(hops) == f.arrival_ns - f.sent_ns, f
        h = packet_hops(f, begin)
        assert (h.sender_to_proxy, h.proxy, h.hold, h.proxy_to_receiver) == tuple(hops)
        assert h.trip == f.arrival_ns - f.sent_ns and h.testbed == h.trip - f.hold_ns
        for name, v in zip(("sender_to_proxy", "proxy", "", "proxy_to_receiver"), hops,
                           strict=True):  # fmt: skip
            if name:
                got[name].append(v)
        testbed.append(h.testbed)
        if f.used is not None:  # waited from its receipt to the computation that used it
            assert h.receiver_wait == begin[(f.receiver, f.used)] - f.arrival_ns >= 0, f
            got["receiver_wait"].append(h.receiver_wait)
    assert testbed, "no packet arrived"
    for row in t["per_hop"]:
        want = got[row["hop"]]
        assert row["ms_p50"] == pytest.approx(np.percentile(want, 50) / 1e6), row
        assert row["ms_max"] == pytest.approx(max(want) / 1e6), row
    assert t["testbed_latency_ms_p99"] == pytest.approx(np.percentile(testbed, 99) / 1e6)
    cpu = t["cpu_ms_per_step"]
    assert cpu and all(c["ms_p50"] is not None and c["ms_p50"] >= 0 for c in cpu), cpu


def checked(tmp_path, scenario):
    """The record, its timing report; asserts the timing model holds, the hops add up and
    --fates is exact."""
    rec = read_run(tmp_path / "run" / "run.mcap")
    assert rec.steps == rec.run_info["steps"]
    fates, steps = fates_of(rec)
    period = rec.run_info["timing"]["period_ns"]
    assert fate_problems(rec.scenario, fates, steps, rec.steps, period_ns=period) == []
    sc = load_scenario(scenario, realtime=True).with_overrides(steps=rec.steps)
    again = run_realtime(sc, recorded_timing(rec))
    for name in ("x", "z", "x_hat", "u"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name), err_msg=name)
    t = timing_report(rec)
    hop_checks(fates, steps, t)
    return rec, t


@pytest.mark.parametrize(("attack", "per_process"), [(False, 1), (True, 1), (True, 4)])
def test_50_hz_runs_on_time_and_replays_bit_for_bit(tmp_path, attack: bool,
                                                    per_process: int) -> None:  # fmt: skip
    text = WEDGE.read_text()
    if not attack:
        text = text.replace("probability = 0.3", "probability = 0.0")
    path = tmp_path / "wedge.toml"
    path.write_text(text)  # a lockstep file: --realtime --speed 5 makes it 50 Hz
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", "--agents-per-process",
                         str(per_process), steps=100)  # fmt: skip
    out, err = done(proc, run_id, both=True)
    _, t = checked(tmp_path, path)
    assert (t["mode"], t["period_ms"], t["clock"]) == ("realtime", 20.0, "monotonic")
    # the one warning iff over 10 % came late (how many do is the machine's: the bench's)
    warned = [line for line in err.splitlines() if "% of the packets were late" in line]
    assert len(warned) == (t["late_rate"] > 0.10), (warned, t["late_rate"])
    (line,) = [line for line in out.splitlines() if line.startswith("  real time at 20 ms")]
    # the line's quantiles come from the recorder's log-binned tally (to about 0.5 %, no
    # second read of the record); analyze's are exact
    got = re.search(r"testbed latency p50 ([0-9.e+-]+) ms, p99 ([0-9.e+-]+) ms, late rate ", line)
    assert got is not None, line
    want = (t["testbed_latency_ms_p50"], t["testbed_latency_ms_p99"])
    assert [float(v) for v in got.groups()] == pytest.approx(want, rel=0.01), line
    replay = simulate(path, fates=tmp_path / "run" / "run.mcap")  # `simulate --fates`
    assert replay.figures["fates_replay"] == "the record's states, bit for bit"
    dropped = sum(link["dropped"] for link in t["per_link"])
    assert (dropped > 0) == attack
    assert all(a["steps_recorded"] == 100 for a in t["per_agent"])


LATENCY_3 = "[[attack.latency]]\ntargets = [3]\nms = 30\n"


@pytest.mark.parametrize("late", ["drop", "use"])
def test_30_ms_latency_on_one_followers_in_links(tmp_path, late: str) -> None:
    """Held 30 ms at a 20 ms period (deadline 10 ms): every packet into 3 late, the rest not
    held. With late = "drop" the file is a lockstep one run with --realtime (its latency
    table is taken once the flag made it real time)."""
    if late == "drop":
        path = tmp_path / "wedge.toml"
        path.write_text(WEDGE.read_text() + "\n" + LATENCY_3)
        with pytest.raises(ScenarioError, match=r"attack\.latency: a real-time fault"):
            load_scenario(path)  # the file alone is refused
        proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5")
    else:
        path = wedge_file(tmp_path, LATENCY_3, late=late)
        proc, run_id = start(tmp_path, path)
    err = done(proc, run_id)
    rec, t = checked(tmp_path, path)
    assert (t["period_ms"], t["late"]) == (20.0, late)
    others = []  # the p50 latency of each link no attack holds
    for link in t["per_link"]:
        if link["receiver"] == 3:
            assert link["late_rate"] == 1.0
            assert link["latency_ms_p50"] >= 30.0
        else:
            others.append(link["latency_ms_p50"])
    assert sorted(others)[len(others) // 2] < 30.0, t["per_link"]  # not held
    for f in fates_of(rec)[0]:  # the attack's hold, on exactly the attacked links
        if f.arrival_ns is not None:
            assert f.hold_ns == (30_000_000 if f.receiver == 3 else 0), f
    r3 = next(r for r in t["per_receiver"] if r["receiver"] == 3)
    assert r3["bound_exceeded"] and r3["burst_bound"] == 3
    net = measured_network(rec)  # `check --run`: Theorem 1 with the network's own bursts
    assert (net.longest_burst, net.worst_receiver, net.bound_exceeded) == (STEPS, 3, True)
    m = analyse(rec)
    words = m["timing"]["sentences"]
    rows = dict(r for r in timing_rows(m) if r[0])  # the report's timing table
    p50 = t["testbed_latency_ms_p50"]
    assert rows["testbed latency"].startswith(f"p50 {p50:.3g} ms, p99 ")
    assert {f"hop {h}" for h in HOPS} <= rows.keys()
    # other receivers may be named too: a loaded host makes their bursts (attack + late) > d
    assert words[0].startswith("Theorem 1 assumes bursts of at most d = 3;")
    assert f"receiver 3 saw {STEPS}" in words[0]
    assert "link 2 -> 3: 100 % of its packets late" in " ".join(words)
    warned = [line for line in err.splitlines() if "warning" in line]
    late = [line for line in warned if "% of the packets were late at a period of 20 ms" in line]
    finer = resolution_warning(rec.scenario, 20.0, t["testbed_latency_ms_p99"])
    rest = [line for line in warned if line not in late]
    assert len(late) == 1 and len(rest) == (finer is not None), warned
    if finer is not None:  # the run's p99 from the tally (about 0.5 %), analyze's exact
        assert re.sub(r"\([0-9.]+ ms\)", "(P ms)", rest[0]) == re.sub(
            r"\([0-9.]+ ms\)", "(P ms)", finer
        ), rest
    if late == "use":  # an older packet used, with its true age, at a later step it came by
        fates = [f for f in fates_of(rec)[0] if f.receiver == 3]
        assert any(f.used is not None and f.used > f.step for f in fates)


def _longest_miss(rec, agent: int) -> tuple[int, int]:
    """The first step and the length of the agent's longest run of missed steps."""
    missed = sorted(a.step for a in fates_of(rec)[1] if a.agent == agent and a.missed)
    runs: list[list[int]] = []  # [first, length]
    for k in missed:
        if runs and k == runs[-1][0] + runs[-1][1]:
            runs[-1][1] += 1
        else:
            runs.append([k, 1])
    first, length = max(runs, key=lambda r: r[1], default=[-1, 0])
    return first, length


def _stall_checks(rec, t, stalled: int, *, low: int = STALL_STEPS,
                  high: int = STALL_STEPS + SLACK_STEPS) -> None:  # fmt: skip
    """The stalled process missed between `low` and `high` steps in one run (a loaded host
    may add to a stall, never take from it), the others ran on, and its packets went missing
    meanwhile."""
    per = {a["agent"]: a for a in t["per_agent"]}
    _, run = _longest_miss(rec, stalled)
    assert low <= run <= high, (low, run, high, per[stalled])
    for a, row in per.items():
        assert row["steps_recorded"] == STALL_RUN  # every step of every agent
        if a != stalled:
            assert _longest_miss(rec, a)[1] < low // 2, row  # not frozen with it
    for link in t["per_link"]:
        if link["sender"] == stalled:  # missing over the stall (and late on a busy host)
            assert link["missing"] >= low, link


def test_a_file_stall_of_500_ms_at_20_ms(tmp_path) -> None:
    path = wedge_file(tmp_path, "[[attack.stall]]\nagent = 2\nstep = 15\nms = 500\n")
    proc, run_id = start(tmp_path, path, steps=STALL_RUN)
    done(proc, run_id)
    rec, t = checked(tmp_path, path)
    _stall_checks(rec, t, 2)
    assert _longest_miss(rec, 2)[0] == 15  # frozen from tick 15, so step 15 on is missed


class Watch:
    """The run's AgentStep and Applied records as they come (an open run: no credentials)."""

    def __init__(self, port: int, run_id: str) -> None:
        self.session = open_client(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)), timeout=60)
        self.run_id, self.step, self.applied = run_id, -1, []
        self.reached, self.got_applied = threading.Event(), threading.Event()
        self.at = 15
        self.subs = [
            self.session.declare_subscriber(names.name(run_id, "agent", "*", "timing"),
                                            self._on_step),
            self.session.declare_subscriber(names.applied(run_id, "agent/*"), self._on_applied),
        ]  # fmt: skip

    def _on_step(self, sample) -> None:
        a = decode(sample.payload.to_bytes(), AgentStep)
        if a.agent == 1 and a.step >= self.at:
            self.reached.set()

    def _on_applied(self, sample) -> None:
        self.applied.append(decode(sample.payload.to_bytes(), Applied))
        self.got_applied.set()

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _agent_pid(run_id: str, agent: int, timeout: float = 60.0) -> int:
    """The pid of agent's process, once it is up (psutil's scan: slow on a loaded host)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in psutil.process_iter(["cmdline"]):
            cmd = p.info["cmdline"] or []
            if "agent" in cmd and run_id in cmd and cmd[cmd.index("--ids") + 1] == str(agent):
                return p.pid
        threading.Event().wait(0.1)  # a retry's back-off: its process is not started yet
    raise AssertionError(f"no process of agent {agent}")


@pytest.mark.parametrize("how", ["sigstop", "live"])
def test_a_stall_by_sigstop_or_a_live_command(tmp_path, how: str) -> None:
    """500 ms frozen at 20 ms: a real SIGSTOP / SIGCONT, or the live Stall command."""
    path = wedge_file(tmp_path)
    port = free_port()
    proc, run_id = start(tmp_path, path, steps=STALL_RUN, port=port)
    watch = Watch(port, run_id)
    low, high = STALL_STEPS, STALL_STEPS + SLACK_STEPS
    try:
        pid = _agent_pid(run_id, 2) if how == "sigstop" else None  # found before step 15
        assert watch.reached.wait(120), "the run did not reach step 15"
        if pid is not None:
            before = time.monotonic()
            os.kill(pid, signal.SIGSTOP)
            stopped = time.monotonic()  # stopped by now, and until `going` at least
            threading.Event().wait(0.5)  # the stall itself, not a synchronisation
            going = time.monotonic()
            os.kill(pid, signal.SIGCONT)
            after = time.monotonic()
            # as long as it was stopped (a loaded host oversleeps): from inside a period, at
            # least the ticks wholly in it are missed
            low = math.floor((going - stopped) * 1e3 / PERIOD_MS) - 1
            high = math.ceil((after - before) * 1e3 / PERIOD_MS) + 1 + SLACK_STEPS
        else:
            watch.session.put(names.attack_control(run_id), encode(Stall(2, 500.0)))
            assert watch.got_applied.wait(60)
            assert watch.applied[0].command == Stall(2, 500.0)
        done(proc, run_id)
    finally:
        watch.close()
    rec, t = checked(tmp_path, path)
    _stall_checks(rec, t, 2, low=low, high=high)
    if how == "live":
        assert any(isinstance(m, Applied) for m in rec.other["agent/2/applied"])


def test_an_external_agent_runs_in_real_time(tmp_path) -> None:
    """`testudo agent --connect` on "another host" (127.0.0.2, its own credentials): it learns
    the run's schedule from the clock's tick, with no flag of its own."""
    path = tmp_path / "wedge.toml"
    path.write_text(WEDGE.read_text())
    port = free_port()
    endpoint = f"tcp/127.0.0.2:{port}"
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", "--external", "3",
                         "--listen", endpoint)  # fmt: skip
    try:
        line = proc.stdout.readline().decode()  # printed once the run waits for agent 3
        assert "waiting for external agents [3]" in line, line
        cred = tmp_path / "run" / "credentials" / "agent-3.cred"
        env = {**os.environ, "TESTUDO_CREDENTIALS": str(cred)}
        agent = subprocess.run(cli("agent", "--connect", endpoint, "--run-id", run_id, "--id", "3"),
                               cwd=ROOT, capture_output=True, timeout=120, env=env)  # fmt: skip
        assert agent.returncode == 0, agent.stderr.decode()
    finally:
        done(proc, run_id)
    _, t = checked(tmp_path, path)
    per = {a["agent"]: a for a in t["per_agent"]}
    assert per[3]["steps_recorded"] == STEPS and per[3]["missed_steps"] < STEPS // 2
    for link in t["per_link"]:
        if link["sender"] == 3:  # its receivers heard it (on time or not: the bench's)
            assert link["packets"] > STEPS // 2, link


def test_a_refused_policy_is_one_line_and_the_normal_policy() -> None:
    """SCHED_FIFO at a priority the kernel refuses, and a nice value that is no number: one
    line naming both, this process's policy unchanged; the GIL's hand-over shortened."""
    before = sys.getswitchinterval()
    try:
        line = take_priority({POLICY_ENV: "500", PRIORITY_ENV: "fast"})
        assert sys.getswitchinterval() == pytest.approx(REALTIME_SWITCH_S)
    finally:
        sys.setswitchinterval(before)
    assert re.fullmatch(r"real time: kept the normal priority \(SCHED_FIFO 500 refused: .+; "
                        r"nice fast refused: .+\)", line), line  # fmt: skip
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert take_priority({}) is None and sys.getswitchinterval() == before  # not asked


def test_the_roles_on_a_steps_path_get_the_real_time_scheduling_and_runtimes() -> None:
    """Real time: SCHED_FIFO (hub above proxy above clock and agents) and nice for the roles on
    a step's path, one-thread Zenoh runtimes for all but the dashboard; the launcher's own
    settings win; lockstep adds only the launcher's pid."""
    got = {r: role_env({}, r, realtime=True) for r in ("router", "proxy", "agent/3", "recorder",
                                                      "dashboard")}  # fmt: skip
    assert [got[r].get(POLICY_ENV) for r in ("router", "proxy", "agent/3")] == [
        str(REALTIME_FIFO[r]) for r in ("router", "proxy", "agent")
    ]
    assert POLICY_ENV not in got["recorder"] and PRIORITY_ENV not in got["dashboard"]
    assert all(got[r][RUNTIME_ENV] == REALTIME_RUNTIME for r in ("router", "agent/3", "recorder"))
    assert RUNTIME_ENV not in got["dashboard"]
    own = role_env({POLICY_ENV: "0", RUNTIME_ENV: "(app: (worker_threads: 2))"}, "proxy",
                   realtime=True)  # fmt: skip
    assert own[POLICY_ENV] == "0" and own[RUNTIME_ENV] == "(app: (worker_threads: 2))"
    assert role_env({"A": "1"}, "proxy", realtime=False) == {"A": "1", PARENT_ENV:
                                                             str(os.getpid())}  # fmt: skip


def test_tick_zero_on_the_receivers_own_clock() -> None:
    """One host: the clock's tick 0 itself; another: the same lead after the tick came."""
    assert start_on_my_clock(5_000, 4_000, 90_000, same_host=True) == 5_000
    assert start_on_my_clock(5_000, 4_000, 90_000, same_host=False) == 91_000


def test_live_latency_switch_and_tune() -> None:
    sc = parse_scenario(
        wedge_text('[[attack.latency]]\nname = "slow"\ntargets = [3]\nms = 30\n'), "w.toml"
    )
    draw, same = LatencyDraw(sc), LatencyDraw(sc)
    e = Links.of(sc).pairs.index((2, 3))
    assert draw.ms(0)[e] == 30.0
    draw.command(SwitchModel("slow", False, 3))
    assert draw.ms(1)[e] == 0.0
    draw.command(SwitchModel("slow", True))
    draw.command(TuneModel("slow", {"ms": 12.5}))
    assert draw.ms(2)[e] == 12.5
    for k in range(3):
        same.ms(k)  # the draws stay aligned whatever the switches
    assert draw._models[0][2][0].random() == same._models[0][2][0].random()
    with pytest.raises(CommandError, match="max_ms: not a parameter of a fixed latency"):
        draw.command(TuneModel("slow", {"max_ms": 3}))
    with pytest.raises(CommandError, match="ms: -1 is not a number in"):
        draw.command(TuneModel("slow", {"ms": -1}))
    with pytest.raises(CommandError, match="does not reach agent 5"):
        draw.command(SwitchModel("slow", False, 5))


def test_a_live_switch_turns_a_latency_model_off(tmp_path) -> None:
    """SwitchModel by the latency model's name, through the proxy: link 2 -> 3 late until the
    switch, on time after it; the replay still bit for bit (the inboxes hold the outcome)."""
    path = wedge_file(tmp_path, '[[attack.latency]]\nname = "slow"\ntargets = [3]\nms = 30\n')
    port, steps = free_port(), 2 * STEPS  # room for a switch that lands late on a busy host
    proc, run_id = start(tmp_path, path, port=port, steps=steps)
    watch = Watch(port, run_id)
    got = threading.Event()
    applied = watch.session.declare_subscriber(names.applied(run_id, "proxy"),
                                               lambda s: got.set())  # fmt: skip
    try:
        assert watch.reached.wait(120), "the run did not reach step 15"
        watch.session.put(names.attack_control(run_id), encode(SwitchModel("slow", False)))
        assert got.wait(60)
        done(proc, run_id)
    finally:
        applied.undeclare()
        watch.close()
    rec, _ = checked(tmp_path, path)
    (when,) = [m.step for m in rec.other["proxy/applied"] if m.error is None]
    assert 15 <= when < steps - 10
    held = {f.step: (f.arrival_ns - f.sent_ns) / 1e6 for f in fates_of(rec)[0]
            if (f.sender, f.receiver) == (2, 3) and f.arrival_ns is not None}  # fmt: skip
    assert all(ms >= 30.0 for k, ms in held.items() if k < when)  # held by the proxy
    after = sorted(ms for k, ms in held.items() if k >= when)
    assert after and after[len(after) // 2] < 30.0  # no longer held
    holds = {f.step: f.hold_ns for f in fates_of(rec)[0]
             if (f.sender, f.receiver) == (2, 3) and f.arrival_ns is not None}  # fmt: skip
    assert {h for k, h in holds.items() if k < when} == {30_000_000}
    assert {h for k, h in holds.items() if k >= when} == {0}
