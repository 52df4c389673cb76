"""The replay and the live dashboard in real headless Chromium (Debian's, driven by playwright).

- `testudo replay`'s app on a recorded run: the test moves the `Step` slider as a user does
  (its number box, its keys), and the status and the drawn positions follow the record;
  `Play` and `Pause` move and hold it.
- The paper's scenarios at step 500, live (fed over Zenoh) and in replay, in the Leader frame:
  every agent is within the camera's view as the browser itself reports the camera (position,
  look-at, field of view, aspect), and the markers are on screen.

Set TESTUDO_SCREENSHOT_REPLAY=docs/figures/replay.png to store the README's replay figure.
"""

from __future__ import annotations

import io
import os
import re
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for
from test_dashboard import matched_publisher

from testudo.agents.simulate import run_once
from testudo.analysis.reader import read_run
from testudo.dashboard.app import DashboardApp
from testudo.dashboard.replay import ReplayApp
from testudo.dashboard.scene import FOLLOWER, camera_pose, camera_sees
from testudo.logformat import names
from testudo.model.messages import StateBatch, encode
from testudo.model.scenario import load_scenario
from testudo.network.proxy import step_record
from testudo.network.session import Endpoints, free_port, open_session
from testudo.network.simulated import record_run

pytestmark = [pytest.mark.browser, pytest.mark.zenoh]
VIEWPORT = {"width": 1200, "height": 850}
# In the browser: the printed example (its formation diverges, to 4.6e44 by step 500: beyond
# float32) and the attack-aware design (bounded formation, states near 1e25). Every paper
# scenario is checked without a browser in tests/test_dashboard.py and tests/test_replay.py.
PAPER = ["paper-example-1", "paper-example-2-robust"]
TIMEOUT_S = 120.0  # software WebGL on a loaded machine draws a frame in seconds, not ms


# a frame of software WebGL takes seconds on a loaded machine: the UI waits long
wait_ui = partial(wait_for, timeout=TIMEOUT_S, poll=0.05)


def open_page(browser, url: str):
    from playwright.sync_api import expect

    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(TIMEOUT_S * 1000)
    page.goto(url)
    expect(page.get_by_text("Frame", exact=True)).to_be_visible(timeout=TIMEOUT_S * 1000)
    return page


def step_box(page):
    """The `Step` slider's number box (the text input in the slider's row)."""
    row = page.locator("label", has_text=re.compile(r"^Step$")).locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
    )
    return row.locator("input[type=text]"), row.locator("[role=slider]")


def colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 90) -> int:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array(rgb)).sum(axis=-1) < tol).sum())


def browser_camera_sees_all(server, markers) -> bool:
    """The browser's own camera (as its client reports it) shows every marker."""
    clients = list(server.get_clients().values())
    if not clients:
        return False
    cam = clients[0].camera
    pts = np.array([np.asarray(m.position, float) for m in markers.values()])
    seen = camera_sees(
        pts, position=cam.position, look_at=cam.look_at, fov=cam.fov, aspect=cam.aspect,
        near=0.0, far=np.inf,
    )  # fmt: skip
    return bool(seen.all())


def camera_settled(server, scene) -> bool:
    """The browser reports the camera the dashboard asked for (it follows the formation)."""
    clients = list(server.get_clients().values())
    if not clients:
        return False
    want_pos, want_look, _near, _far = camera_pose(scene.centre, scene.extent)
    cam = clients[0].camera
    scale = max(1.0, float(np.abs(want_pos).max()))
    return bool(
        np.allclose(cam.position, want_pos, atol=1e-3 * scale)
        and np.allclose(cam.look_at, want_look, atol=1e-3 * scale)
    )


# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def wedge_run(tmp_path_factory):
    sc = load_scenario("formation-wedge").with_overrides(steps=120)
    path = tmp_path_factory.mktemp("wedge") / "run.mcap"
    record_run(sc, path)
    return read_run(path)


def test_moving_the_step_slider_redraws_the_record(browser, wedge_run):
    run = wedge_run
    T = run.steps
    with ReplayApp([run], port=0) as app:
        page = open_page(browser, app.url)
        box, thumb = step_box(page)
        for k in (57, 3, 88):
            box.fill(str(k))
            box.press("Enter")
            assert wait_ui(lambda k=k: app.step.value == k), app.step.value
            assert app.wait_drawn(app.version, TIMEOUT_S)
            assert wait_ui(lambda k=k: f"step {k} / {T}" in page.inner_text("body"))
            scene = app.tracks[0].scene
            assert scene.shown_step == k
            for i in run.scenario.agent_ids:
                got = np.asarray(scene.markers[i].position)[:2]
                np.testing.assert_allclose(got, scene.to_scene(run.x[k, i, [0, 1]]))
        thumb.focus()
        thumb.press("End")  # the slider's own keys
        assert wait_ui(lambda: app.step.value == T - 1), app.step.value
        assert wait_ui(lambda: f"step {T - 1} / {T}" in page.inner_text("body"))
        thumb.press("Home")
        assert wait_ui(lambda: app.step.value == 0)
        app.speed.value = 20.0
        page.get_by_role("button", name="Play").click()
        assert wait_ui(lambda: app.step.value >= 10), app.step.value
        page.get_by_role("button", name="Pause").click()
        assert wait_ui(lambda: not app.playing)
        held = app.step.value
        assert app.wait_drawn(app.version, TIMEOUT_S) and app.step.value == held
        assert wait_ui(lambda: f"step {held} / {T}" in page.inner_text("body"))
        page.close()


@pytest.mark.parametrize("name", PAPER)
def test_paper_scenario_in_view_at_step_500_in_replay(browser, tmp_path, name):
    sc = load_scenario(name).with_overrides(steps=501)
    record_run(sc, tmp_path / "run.mcap")
    with ReplayApp([read_run(tmp_path / "run.mcap")], port=0) as app:
        assert app.frame.value == "Leader"
        page = open_page(browser, app.url)
        _box, thumb = step_box(page)
        thumb.focus()
        thumb.press("End")  # the last step, 500
        assert wait_ui(lambda: app.step.value == 500), app.step.value
        scene = app.tracks[0].scene
        assert wait_ui(lambda: scene.shown_step == 500)
        assert wait_ui(lambda: camera_settled(app.server, scene)), "camera did not follow"
        assert browser_camera_sees_all(app.server, scene.markers)
        assert wait_ui(lambda: "step 500 / 501 · t 50.00 s" in page.inner_text("body"))
        assert colour_pixels(page.screenshot(), FOLLOWER) > 20  # the markers are on screen
        shot = os.environ.get("TESTUDO_SCREENSHOT_REPLAY")
        if shot and name == "paper-example-2-robust":  # the README's figure, at step 150
            app.step.value = 150
            assert wait_ui(lambda: scene.shown_step == 150)
            assert wait_ui(lambda: camera_settled(app.server, scene))
            assert wait_ui(lambda: "step 150 / 501 · t 15.00 s" in page.inner_text("body"))
            save_screenshot(page, Path(shot))
        page.close()


class Feeder:
    """Publishes a simulated run on a run's keys, as the agents and the proxy do."""

    def __init__(self, session, run_id: str) -> None:
        self.session, self.run_id, self.pubs = session, run_id, {}

    def put(self, key: str, msg) -> None:
        if key not in self.pubs:
            self.pubs[key] = matched_publisher(self.session, key)
        self.pubs[key].put(encode(msg))

    def run(self, scenario) -> None:
        def on_step(rec):
            everyone = names.process_name(r.agent for r in rec.states)  # one packed process
            self.put(names.states(self.run_id, everyone), StateBatch(rec.step, list(rec.states)))
            self.put(
                names.proxy_step(self.run_id),
                step_record(rec.decision, rec.inboxes, link=False, missing=[]),
            )

        run_once(scenario, on_step=on_step)

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()


@pytest.fixture(scope="module")
def net():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(Endpoints(listen=(ep,), mode="router"))
    dash = open_session(Endpoints(connect=(ep,)))
    feed = open_session(Endpoints(connect=(ep,)))
    try:
        yield dash, feed
    finally:
        feed.close()
        dash.close()
        router.close()


@pytest.mark.parametrize("name", PAPER)
def test_paper_scenario_in_view_at_step_500_live(browser, net, name):
    dash, feed = net
    sc = load_scenario(name).with_overrides(steps=501)
    rid = f"live{PAPER.index(name)}"
    with DashboardApp(sc, rid, dash, port=0) as app:
        assert app.frame.value == "Leader"
        page = open_page(browser, app.url)
        feeder = Feeder(feed, rid)
        try:
            feeder.run(sc)
        finally:
            feeder.close()
        want = sc.run.steps * (len(sc.agents) + 1)
        assert wait_ui(lambda: app.store.messages >= want), app.store.messages
        assert wait_ui(lambda: app.scene.shown_step == 500)
        assert wait_ui(lambda: camera_settled(app.server, app.scene)), "camera did not follow"
        assert browser_camera_sees_all(app.server, app.scene.markers)
        assert wait_ui(lambda: "step 500 / 501 · t 50.00 s" in page.inner_text("body"))
        assert colour_pixels(page.screenshot(), FOLLOWER) > 20  # the markers are on screen
        page.close()


def save_screenshot(page, path: Path) -> None:
    """A small PNG of the page (the README's figure): downscaled, palette colours."""
    from PIL import Image

    page.add_style_tag(content="[class*='Notification'] { display: none !important; }")
    img = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    img = img.resize((img.width * 3 // 4, img.height * 3 // 4), Image.LANCZOS)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.quantize(colors=128).save(path, optimize=True)
