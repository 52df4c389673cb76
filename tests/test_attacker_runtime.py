"""Plug-in attackers hosted in the proxy of `testudo run` (lockstep; one process per agent and
packed) against the in-process simulator, bit for bit."""

from __future__ import annotations

import itertools
import signal
from pathlib import Path

import numpy as np
import pytest
from test_faults import LiveRun
from test_realtime_run import checked, done, start
from test_runtime import (
    assert_same_states,
    finish,
    launch,
    leftovers,
    read_mcap,
    reference,
    states,
)
from test_runtime_control import Watch

from testudo.agents.realtime import run_realtime
from testudo.agents.simulate import run_once
from testudo.analysis.reader import read_run
from testudo.analysis.timing import recorded_timing
from testudo.api.analyze import analyze
from testudo.api.simulate import simulate
from testudo.dashboard.app import DashboardApp
from testudo.logformat import names
from testudo.model.scenario import load_scenario
from testudo.network.session import free_port

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
STEPS = 60
pytestmark = pytest.mark.zenoh


@pytest.mark.parametrize("packed", [False, True], ids=["per-agent", "packed"])
def test_bernoulli_again_in_processes_equals_the_built_in_bernoulli(tmp_path, packed):
    extra = ["--agents-per-process", "3"] if packed else []
    rid = f"byoa{'p' if packed else ''}"
    proc = launch(SCENARIOS / "wedge-attacker-bernoulli.toml", tmp_path / "run", rid,
                  "--steps", str(STEPS), *extra)  # fmt: skip
    out = finish(proc)
    assert proc.returncode == 0, out
    builtin = load_scenario(SCENARIOS / "formation-wedge.toml").with_overrides(steps=STEPS)
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(builtin, tmp_path))
    steps = msgs[("proxy", "step")]
    want = run_once(builtin).attacked
    assert [m["attacked"] for m in steps] == [np.flatnonzero(a).tolist() for a in want]
    assert sum(m["dropped"] for m in steps) > 0 and leftovers(rid) == []


@pytest.mark.parametrize("name", ["wedge-attacker-jammer", "wedge-attacker-leadercut"])
def test_run_equals_simulate_with_a_plugin_attacker(tmp_path, name):
    rid = name.rsplit("-", 1)[-1]
    proc = launch(SCENARIOS / f"{name}.toml", tmp_path / "run", rid, "--steps", str(STEPS))
    out = finish(proc)
    assert proc.returncode == 0, out
    sc = load_scenario(SCENARIOS / f"{name}.toml").with_overrides(steps=STEPS)
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    sim = read_mcap(tmp_path / "sim.mcap")[("proxy", "step")]
    assert msgs[("proxy", "step")] == sim  # hits and clipped units too
    assert sum(m["dropped"] for m in sim) > 0 and leftovers(rid) == []


def test_a_plugin_that_fails_in_the_proxy_ends_the_run_and_keeps_the_record(tmp_path):
    (tmp_path / "bad.py").write_text(
        "import numpy as np\nfrom testudo import AttackAction\n\n\nclass Bad:\n"
        "    def __init__(self, ctx):\n        self.ctx = ctx\n\n"
        "    def decide(self, view):\n        if view.step == 12:\n"
        "            raise RuntimeError('boom')\n"
        "        return AttackAction(np.zeros(len(self.ctx.units), dtype=bool))\n"
    )
    text = (SCENARIOS / "formation-wedge.toml").read_text()
    scenario = tmp_path / "bad.toml"
    scenario.write_text(
        text.replace("[view]", '[[attack.plugin]]\nattacker = "bad.py:Bad"\n\n[view]')
    )
    proc = launch(scenario, tmp_path / "run", "byoabad", "--steps", "200")
    out = finish(proc)
    assert proc.returncode == 1, out
    line = "testudo run: proxy stopped: testudo: error: Bad (plugin[0]): step 12: decide() raised"
    assert line + " RuntimeError: boom; ending the run" in out, out
    data = read_run(tmp_path / "run" / "run.mcap")
    assert data.steps == 12  # every step before it is on the record
    assert leftovers("byoabad") == []


def test_bernoulli_again_in_real_time_replays_as_the_built_in_bit_for_bit(tmp_path):
    """A real-time run (50 Hz) of BernoulliAgain, hosted in the real-time proxy: `simulate
    --fates` gives its states bit for bit, and so does the built-in Bernoulli DoS on the same
    fates (what each follower had at its deadline)."""
    path = SCENARIOS / "wedge-attacker-bernoulli.toml"
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", steps=100)
    done(proc, run_id)
    rec, _ = checked(tmp_path, path)
    replay = simulate(path, fates=tmp_path / "run" / "run.mcap")  # `simulate --fates`
    assert replay.figures["fates_replay"] == "the record's states, bit for bit"
    builtin = load_scenario(SCENARIOS / "formation-wedge.toml").as_realtime()
    again = run_realtime(builtin.with_overrides(steps=rec.steps), recorded_timing(rec))
    for name in ("x", "z", "x_hat", "u", "attacked"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name), err_msg=name)
    assert rec.attacked[:, 1:].any()


@pytest.mark.parametrize("mode", [("--pace", "20"), ("--realtime", "--speed", "2")],
                         ids=["lockstep", "realtime"])  # fmt: skip
def test_the_dashboards_toggle_switches_a_plugin_off_and_on_and_the_record_shows_when(
    tmp_path, mode
):
    """A dashboard on the run's hub: its `leader-cut on` switch off, then on again; the proxy
    (lockstep or real time) applies and records each at a step, and the plug-in drops
    nothing in between."""
    path = SCENARIOS / "wedge-attacker-leadercut.toml"
    port, rid = free_port(), f"byoalive{len(mode)}"
    proc = launch(path, tmp_path / "run", rid, "--steps", "200", *mode,
                  "--port", str(port))  # fmt: skip
    step_key, applied = names.proxy_step(rid), names.applied(rid, "proxy")
    w = Watch(port, rid, [step_key, applied])
    sc = load_scenario(path).with_overrides(steps=200)
    try:
        with DashboardApp(sc, rid, w.session, port=0) as app:
            switch = app.model_controls.switch["leader-cut"]
            w.until(step_key, lambda m: m["step"] >= 10)
            switch.value = False
            off = w.until(applied, lambda m: True)
            w.until(step_key, lambda m: m["step"] >= off["step"] + 20)
            switch.value = True
            on = w.until(applied, lambda m: True)
        w.until(step_key, lambda m: m["step"] == 199, timeout=120)
    except BaseException:
        proc.terminate()
        raise
    finally:
        w.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    assert off["command"] == {"op": "model", "model": "leader-cut", "on": False}
    assert on["command"] == {"op": "model", "model": "leader-cut", "on": True}
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert [(m["step"], m["command"]["on"]) for m in msgs[("proxy", "applied")]] == [
        (off["step"], False), (on["step"], True)
    ]  # fmt: skip
    steps = {m["step"]: m for m in msgs[("proxy", "step")]}
    cut = [k for k in range(200) if "leader-cut" in steps[k].get("hits", {})]
    assert not [k for k in cut if off["step"] <= k < on["step"]]
    assert min(cut) < off["step"] and max(cut) >= on["step"]
    assert leftovers(rid) == []


def _longest(hits: list[tuple[int, tuple[int, ...]]]) -> dict[tuple[int, ...], int]:
    """Per unit its longest run of consecutive attacked steps, from (step, unit) pairs."""
    by: dict[tuple[int, ...], list[int]] = {}
    for k, u in hits:
        by.setdefault(tuple(u), []).append(k)
    out = {}
    for u, ks in by.items():
        ks, run, best = sorted(ks), 1, 1
        for a, b in itertools.pairwise(ks):
            run = run + 1 if b == a + 1 else 1
            best = max(best, run)
        out[u] = best
    return out


def test_innovation_jammer_in_real_time_replays_bit_for_bit_and_holds_its_budget(tmp_path):
    """A real-time run (50 Hz) of InnovationJammer (sees packets) hosted in the real-time
    proxy: it is shown what crossed the proxy when each step was decided, the record says
    what that was, `simulate --fates` replays the states bit for bit, and every burst is at
    most d. Shown every packet of each step instead, the replay differs."""
    path = SCENARIOS / "wedge-attacker-jammer.toml"
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", steps=100)
    done(proc, run_id)
    rec, _ = checked(tmp_path, path)  # run_realtime on recorded_timing(rec): bit for bit
    replay = simulate(path, fates=tmp_path / "run" / "run.mcap")  # `simulate --fates`
    assert replay.figures["fates_replay"] == "the record's states, bit for bit"
    sights = rec.other["proxy/sight"]
    assert [s.step for s in sights] == list(range(rec.steps))
    assert all(len(s.senders) <= 1 for s in sights)  # one agent per process: the first packet
    d = rec.scenario.attack.plugin[0].max_burst
    hits = rec.model_hits["jammer"]
    assert hits and max(_longest(hits).values()) <= d
    (row,) = [r for r in analyze(tmp_path / "run" / "run.mcap").figures["attack_models"]
              if r["kind"] == "plugin"]  # fmt: skip
    assert row["burst_bound_held"] is True and row["max_burst"] == d
    blind = recorded_timing(rec)
    blind.sights = ()  # the virtual-time view: every packet of the step
    sc = load_scenario(path, realtime=True).with_overrides(steps=rec.steps)
    assert not np.array_equal(run_realtime(sc, blind).attacked, rec.attacked)


BEHIND = """
import numpy as np
from testudo import AttackAction


class Behind:
    def __init__(self, ctx, *, gap: float = 2.0):
        self.ctx, self.gap = ctx, gap

    def decide(self, view):
        x = view.truth  # NaN rows before an agent's first state: no drop
        return AttackAction(np.array([x[0, 0] - x[u, 0] > self.gap for u in self.ctx.units]))
"""


def test_a_plugin_that_sees_truth_in_real_time_sees_the_newest_states_and_replays(tmp_path):
    """sees = "truth" in real time: the newest true state of each agent that reached the
    proxy (its step on the record, never after the step decided); `simulate --fates`
    replays the run bit for bit."""
    (tmp_path / "behind.py").write_text(BEHIND)
    text = (SCENARIOS / "formation-wedge.toml").read_text()
    head, _, tail = text.partition("[attack]")
    table = ('[attack]\nmax_burst = 1000\n\n[[attack.plugin]]\nattacker = "behind.py:Behind"\n'
             'sees = "truth"\n\n')  # fmt: skip
    path = tmp_path / "behind.toml"
    path.write_text(head + table + tail[tail.index("[view]") :])
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", steps=100)
    done(proc, run_id)
    rec, _ = checked(tmp_path, path)
    assert simulate(path, fates=tmp_path / "run" / "run.mcap").figures["fates_replay"] == (
        "the record's states, bit for bit"
    )
    sights = rec.other["proxy/sight"]
    # a step before the one decided, or at most that step (the leader's state of step k,
    # which waits for no inbox, can overtake step k's first packet on a loaded machine)
    assert all(max(s.truth) <= s.step for s in sights) and sights[-1].truth[0] >= 0
    assert sum(max(s.truth) < s.step for s in sights) > len(sights) // 2
    assert rec.attacked[:, 1:].any()


def test_a_plugin_that_fails_in_the_real_time_proxy_ends_the_run_and_keeps_the_record(
    tmp_path,
):
    (tmp_path / "bad.py").write_text(
        "import numpy as np\nfrom testudo import AttackAction\n\n\nclass Bad:\n"
        "    def __init__(self, ctx):\n        self.ctx = ctx\n\n"
        "    def decide(self, view):\n        if view.step == 30:\n"
        "            return AttackAction(np.zeros(2, dtype=bool))\n"
        "        return AttackAction(np.ones(len(self.ctx.units), dtype=bool))\n"
    )
    text = (SCENARIOS / "formation-wedge.toml").read_text()
    scenario = tmp_path / "bad.toml"
    scenario.write_text(
        text.replace("[view]", '[[attack.plugin]]\nattacker = "bad.py:Bad"\n\n[view]')
    )
    proc, run_id = start(tmp_path, scenario, "--realtime", "--speed", "5", steps=200)
    out, err = (b.decode() for b in proc.communicate(timeout=180))
    assert proc.returncode == 1, out + err
    line = ("testudo run: proxy stopped: testudo: error: Bad (plugin[0]): step 30: decide() "
            "returned drop of shape (2,) (bool), expected (6,) bool; ending the run")  # fmt: skip
    assert line in err, err
    data = read_run(tmp_path / "run" / "run.mcap")
    assert data.steps == 30  # every step before it is on the record
    steps = read_mcap(tmp_path / "run" / "run.mcap")[("proxy", "step")]
    assert [m["step"] for m in steps] == list(range(30))
    assert [m["step"] for m in steps if "plugin[0]" in m.get("clipped", {})] == list(
        range(3, 30, 4)
    )  # asked every step, held to d = 3 up to step 29
    assert leftovers(run_id) == []


@pytest.mark.parametrize("mode", [("--pace", "60"), ("--realtime", "--speed", "2")],
                         ids=["lockstep", "realtime"])  # fmt: skip
def test_a_restarted_proxy_refuses_a_plugin_that_saw_and_the_run_ends_in_one_line(tmp_path, mode):
    """kill -9 of the proxy in a run of InnovationJammer: the launcher restarts it at the
    next step, and the new proxy, which cannot rebuild what the jammer saw, says so in one
    line; the run ends and the record keeps every step the first proxy did."""
    path = SCENARIOS / "wedge-attacker-jammer.toml"
    r = LiveRun(tmp_path, f"byoarestart{len(mode)}", "--steps", "600", *mode, scenario=path)
    try:
        step_key = names.proxy_step(r.rid)
        r.watch(step_key)
        r.until(step_key, lambda m: m["step"] >= 20, timeout=60)
        r.child("proxy").send_signal(signal.SIGKILL)
        out = r.finish()
    finally:
        r.kill()
    assert r.proc.returncode == 1, out
    want = ("testudo run: proxy stopped: testudo: error: "
            f'{path}: attack.plugin[0].sees: "packets": a proxy restarted at step ')  # fmt: skip
    (line,) = [ln for ln in out.splitlines() if ln.startswith(want)]
    k = int(line[len(want) :].split()[0])
    assert line.endswith(
        f"step {k} cannot rebuild InnovationJammer's state (it saw the packets of the steps "
        "before, which the new proxy never had); the run cannot go on exactly; ending the run "
        "(the record keeps every step done)"
    ), line
    steps = read_mcap(tmp_path / "run" / "run.mcap")[("proxy", "step")]
    assert [m["step"] for m in steps] == list(range(len(steps))) and len(steps) >= 20
    assert k > len(steps) - 1  # the new proxy was to start after the last step on record
    assert leftovers(r.rid) == []


def test_the_dashboards_number_tunes_a_plugins_param_live_and_the_record_shows_when(tmp_path):
    """A dashboard on the run's hub: BernoulliAgain's `probability` set to 0 from its number,
    then to 1. The proxy applies each at a step: no hit in between; then it asks every step
    and the framework clips it to bursts of d = 3."""
    path = SCENARIOS / "wedge-attacker-bernoulli.toml"
    port, rid, T = free_port(), "byoatune", 200
    proc = launch(path, tmp_path / "run", rid, "--steps", str(T), "--pace", "20",
                  "--port", str(port))  # fmt: skip
    step_key, applied = names.proxy_step(rid), names.applied(rid, "proxy")
    w = Watch(port, rid, [step_key, applied])
    sc = load_scenario(path).with_overrides(steps=T)
    try:
        with DashboardApp(sc, rid, w.session, port=0) as app:
            number = app.model_controls.params["bernoulli-again"]["probability"]
            assert number.value == pytest.approx(0.3)
            w.until(step_key, lambda m: m["step"] >= 10)
            number.value = 0.0
            zero = w.until(applied, lambda m: True)
            w.until(step_key, lambda m: m["step"] >= zero["step"] + 20)
            number.value = 1.0
            one = w.until(applied, lambda m: True)
        w.until(step_key, lambda m: m["step"] == T - 1, timeout=120)
    except BaseException:
        proc.terminate()
        raise
    finally:
        w.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    assert zero["command"] == {"op": "tune", "model": "bernoulli-again",
                               "values": {"probability": 0.0}}  # fmt: skip
    assert one["command"]["values"] == {"probability": 1.0}
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert [m["step"] for m in msgs[("proxy", "applied")]] == [zero["step"], one["step"]]
    steps = {m["step"]: m for m in msgs[("proxy", "step")]}
    hit = [k for k in range(T) if steps[k].get("hits", {}).get("bernoulli-again")]
    assert min(hit) < zero["step"] and not [k for k in hit if zero["step"] <= k < one["step"]]
    after = range(one["step"], T)
    for u in range(1, 7):  # d = 3: hit three steps, clipped the fourth, again and again
        got = [k for k in after if [u] in steps[k].get("hits", {}).get("bernoulli-again", [])]
        assert got == [k for k in after if (k - one["step"]) % 4 != 3], u
    assert leftovers(rid) == []
