"""The live dashboard of a real-time run, without a browser: the timing panel fed over Zenoh
with one PacketFate / AgentStep per put (as the agent processes publish them), and the stall
and latency controls publishing their commands on names.attack_control."""

from __future__ import annotations

import pytest
from conftest import wait_for
from test_dashboard import Commands, Feeder
from test_dashboard_timing import LATENCY_AND_STALL, by_hand, wedge_text

from testudo.analysis.reader import read_run
from testudo.analysis.timing import fates_of
from testudo.dashboard.app import DashboardApp
from testudo.logformat import names
from testudo.model.messages import AgentStep, Applied, Stall, SwitchModel, TuneModel
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.simulated import record_realtime

pytestmark = pytest.mark.zenoh


def press(button) -> None:
    """A click, as viser's websocket handler delivers it."""
    for cb in button._impl.update_cb:
        cb(None)


def test_the_live_timing_panel_counts_the_fates_as_they_come(hub_clients, tmp_path) -> None:
    dash, feed = hub_clients
    sc = parse_scenario(wedge_text(LATENCY_AND_STALL, dt=0.02), "w.toml").with_overrides(steps=80)
    record_realtime(sc, tmp_path / "rt.mcap")
    fates, steps = fates_of(read_run(tmp_path / "rt.mcap"))
    rid = "rtlive"
    feeder = Feeder(feed, rid)
    with DashboardApp(sc, rid, dash, port=0) as app:
        assert app.realtime_controls.enabled  # a real-time file
        try:
            for k in range(80):  # step by step, as a run publishes them
                for f in (f for f in fates if f.step == k):
                    feeder.put(names.packet_fate(rid, f.receiver), f)
                for a in (a for a in steps if a.step == k):
                    feeder.put(names.agent_step(rid, a.agent), a)
            n = len(fates) + len(steps)
            assert wait_for(lambda: app.timing.records >= n, 20.0), (app.timing.records, n)
        finally:
            feeder.close()
        assert app.wait_drawn(app.store.version, 10.0)
        text = app.timing_panel.content
        assert f"up to step 79: {len(fates)} packet fates, {len(steps)} agent steps" in text
        assert (
            "**period** 20 ms by the ticks, 20 ms measured (dt = 20 ms)" in text
            and "clock virtual" in text
        )
        for agent in range(1, 7):
            late, passed, missed, overruns = by_hand(fates, steps, agent, 0, 79)
            rate = f"{100 * late / passed:.1f} %"
            assert f"| {agent} | {rate} | " in text and f" {late} / {passed} | {overruns} | " \
                f"{missed} |" in text  # fmt: skip
        assert by_hand(fates, steps, 3, 0, 79)[0] > 0 and by_hand(fates, steps, 2, 0, 79)[2] == 25


def test_stall_and_latency_controls_publish_and_mirror(hub_clients) -> None:
    dash, feed = hub_clients
    extra = LATENCY_AND_STALL.replace("ms = 30", 'ms = 30\nname = "slow-3"')
    extra += '[[attack.latency]]\nsenders = [0]\ndistribution = "uniform"\nmax_ms = 8\n'
    sc = parse_scenario(wedge_text(extra, dt=0.02), "w.toml")
    rid = "rtctl"
    attack = Commands(feed, names.attack_control(rid))
    feeder = Feeder(feed, rid)
    with DashboardApp(sc, rid, dash, port=0) as app:
        rt, mc = app.realtime_controls, app.model_controls
        assert sorted(mc.switch) == ["latency[1]", "slow-3"]
        assert sorted(mc.params["slow-3"]) == ["ms"] and sorted(mc.params["latency[1]"]) == [
            "max_ms"
        ]
        rt.agent.value = "2"
        rt.ms.value = 500.0
        press(rt.button)
        mc.switch["slow-3"].value = False
        mc.params["slow-3"]["ms"].value = 40.0
        mc.params["latency[1]"]["max_ms"].value = 12.0
        assert attack.take(4) == [
            {"op": "stall", "agent": 2, "ms": 500.0},
            {"op": "model", "model": "slow-3", "on": False},
            {"op": "tune", "model": "slow-3", "values": {"ms": 40.0}},
            {"op": "tune", "model": "latency[1]", "values": {"max_ms": 12.0}},
        ]
        assert rt.note.content == "sent: freeze agent 2 for 500 ms"
        rt.ms.value = 0.0  # the browser's min is 1, a message could still say 0
        press(rt.button)
        assert rt.note.content == "stall not sent: ms must be > 0 and at most 1e+09, got 0"
        # applied elsewhere (`testudo attack`, the wire): shown, not sent back
        feeder.put(names.applied(rid, "proxy"), Applied(9, TuneModel("slow-3", {"ms": 45.0})))
        feeder.put(names.applied(rid, "proxy"), Applied(9, SwitchModel("slow-3", True)))
        feeder.put(names.name(rid, "agent", 2, "applied"), Applied(11, Stall(2, 250.0)))
        assert wait_for(lambda: app.store.messages >= 3)
        assert app.wait_drawn(app.store.version, 5.0)
        assert mc.params["slow-3"]["ms"].value == pytest.approx(45.0)
        assert mc.switch["slow-3"].value is True
        assert "- step 9: model slow-3 set to ms = 45\n" in app.status.content
        assert "- step 11: agent 2's process frozen for 250 ms" in app.status.content
        assert attack.q.empty()
    feeder.close()
    attack.sub.undeclare()


def test_a_lockstep_run_disables_the_real_time_controls(hub_clients) -> None:
    dash, feed = hub_clients
    sc = load_scenario("formation-wedge")
    rid = "rtlock"
    attack = Commands(feed, names.attack_control(rid))
    feeder = Feeder(feed, rid)
    with DashboardApp(sc, rid, dash, port=0) as app:
        rt = app.realtime_controls
        assert not rt.enabled and rt.agent.disabled and rt.ms.disabled
        assert rt.note.content.startswith("a lockstep run")
        assert app.model_controls.switch.keys().isdisjoint({"latency[0]"})
        press(rt.button)  # a stale browser's click: nothing sent
        assert rt.sent == [] and attack.q.empty()
        assert app.wait_drawn(app.store.version, 5.0)
        assert app.timing_panel.content.startswith("**timing** lockstep:")
        # `run --realtime` of this lockstep file: its timing records switch the panel on
        feeder.put(names.agent_step(rid, 1), AgentStep(0, 1, 0, "monotonic", begin_ns=0))
        assert wait_for(lambda: app.timing.records >= 1)
        assert wait_for(lambda: rt.enabled and "**timing** real time" in app.timing_panel.content)
        press(rt.button)
        assert attack.take(1) == [{"op": "stall", "agent": 6, "ms": 500.0}]
    feeder.close()
    attack.sub.undeclare()
