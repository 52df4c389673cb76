"""The timing panel and the stall control in real headless Chromium (Debian's, via playwright).

- `testudo replay` of a real-time record (`simulate --realtime --record`, a latency on agent
  3's in-links and a 500 ms stall of agent 2): the browser shows the timing panel of the step
  the `Step` slider is at, with the record's own counts.
- The live dashboard of a real-time run: clicking `Stall` publishes the Stall command.
"""

from __future__ import annotations

import pytest
from test_dashboard import Commands
from test_dashboard_timing import LATENCY_AND_STALL, wedge_text
from test_replay_browser import TIMEOUT_S, open_page, step_box, wait_ui

from testudo.analysis.reader import read_run
from testudo.dashboard.app import DashboardApp
from testudo.dashboard.replay import ReplayApp
from testudo.logformat import names
from testudo.model.scenario import parse_scenario
from testudo.network.session import Endpoints, free_port, open_session
from testudo.network.simulated import record_realtime

pytestmark = [pytest.mark.browser, pytest.mark.zenoh]
SCENARIO = parse_scenario(wedge_text(LATENCY_AND_STALL, dt=0.02), "wedge-rt.toml")


def test_the_replay_of_a_real_time_record_shows_its_timing_panel(browser, tmp_path):
    record_realtime(SCENARIO.with_overrides(steps=100), tmp_path / "rt.mcap")
    run = read_run(tmp_path / "rt.mcap")
    with ReplayApp([run], port=0) as app:
        page = open_page(browser, app.url)
        box, _thumb = step_box(page)
        for k in (30, 60):
            box.fill(str(k))
            box.press("Enter")
            assert wait_ui(lambda k=k: app.step.value == k), app.step.value
            assert app.wait_drawn(app.version, TIMEOUT_S)
            view = app.timing.view(k, period_ms=app.timing_period)
            head = f"up to step {k}: {view.fates} packet fates, {view.agent_steps} agent steps"
            assert wait_ui(lambda head=head: head in page.inner_text("body")), head
            body = page.inner_text("body")
            assert (
                "timing real time" in body
                and "period 20 ms by the ticks, 20 ms measured (dt = 20 ms)" in body
            )
            three, two = view.agents[3], view.agents[2]
            assert three.late_rate == 1.0 and f"{three.late} / {three.late}" in body
            assert f"{two.overruns}\t{two.missed}" in body  # agent 2's row: frozen from step 40
        assert view.agents[2].missed == 21  # steps 40..60
        page.close()


def test_the_stall_button_publishes_the_command(browser):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(Endpoints(listen=(ep,), mode="router"))
    dash, feed = (open_session(Endpoints(connect=(ep,))) for _ in range(2))
    attack = Commands(feed, names.attack_control("rtb"))
    try:
        with DashboardApp(SCENARIO, "rtb", dash, port=0) as app:
            page = open_page(browser, app.url)
            page.get_by_role("button", name="Stall", exact=True).click()
            assert attack.take(1, timeout=TIMEOUT_S) == [{"op": "stall", "agent": 6, "ms": 500.0}]
            assert wait_ui(lambda: "sent: freeze agent 6 for 500 ms" in page.inner_text("body"))
            page.close()
    finally:
        attack.sub.undeclare()
        for s in (feed, dash, router):
            s.close()
