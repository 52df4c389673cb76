"""Plug-in attackers hosted in the proxy of `testudo run` (lockstep; one process per agent and
packed) against the in-process simulator, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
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


def test_the_dashboards_toggle_switches_a_plugin_off_and_on_and_the_record_shows_when(tmp_path):
    """A dashboard on the run's hub: its `leader-cut on` switch off, then on again; the proxy
    applies and records each at a step, and the plug-in drops nothing in between."""
    path = SCENARIOS / "wedge-attacker-leadercut.toml"
    port, rid = free_port(), "byoalive"
    proc = launch(path, tmp_path / "run", rid, "--steps", "200", "--pace", "20",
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
