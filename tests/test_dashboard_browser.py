"""The dashboard in real headless Chromium (Debian's, driven by playwright; no browser download).

`testudo run` starts the whole runtime with its dashboard; the test opens the printed URL,
checks the agents are drawn, clicks `DoS on agent 3`, unchecks it later, and reads the
recorder's run.mcap: receiver 3 attacked at exactly the steps from the applied force to the
applied release, and both commands recorded with their steps.

Set TESTUDO_SCREENSHOT=docs/figures/dashboard.png to store the screenshot taken during the attack.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from testudo.logformat import names
from testudo.model.scenario import parse_scenario
from testudo.network import security
from testudo.network.session import Endpoints, free_port, open_session

pytestmark = [pytest.mark.browser, pytest.mark.zenoh]
PACE_HZ = 20.0
UI_TIMEOUT_MS = 120_000


def read_log(path: Path, run_id: str) -> tuple[dict[int, list[int]], list[dict]]:
    """(attacked receivers per step, applied proxy records) from an MCAP log."""
    from mcap.reader import make_reader

    steps: dict[int, list[int]] = {}
    applied: list[dict] = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            obj = json.loads(message.data)
            if channel.topic == names.proxy_step(run_id):
                steps[obj["step"]] = obj["attacked"]
            elif channel.topic == names.applied(run_id, "proxy"):
                applied.append(obj)
    return steps, applied


@pytest.fixture
def wedge(tmp_path):
    """formation-wedge without random attacks: only the dashboard's clicks attack anyone."""
    text = (ROOT / "scenarios" / "formation-wedge.toml").read_text()
    text = text.replace("probability = 0.3", "probability = 0.0").replace(
        "steps = 300", "steps = 100000"
    )
    path = tmp_path / "wedge.toml"
    path.write_text(text)
    return parse_scenario(text, str(path)), path


def blue_pixels(png: bytes) -> int:
    """Pixels close to the follower colour (40, 110, 220) in a screenshot."""
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array([40, 110, 220])).sum(axis=-1) < 90).sum())


def save_screenshot(page, path: Path) -> None:
    """A small PNG of the page (the README's figure): downscaled, palette colours."""
    import io

    from PIL import Image

    # viser's "software WebGL" notice would cover the scene: hide it when it is there.
    page.add_style_tag(content="[class*='Notification'] { display: none !important; }")
    img = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    img = img.resize((img.width * 3 // 4, img.height * 3 // 4), Image.LANCZOS)
    img.quantize(colors=128).save(path, optimize=True)


def test_click_dos_on_agent_3_in_a_testudo_run(browser, tmp_path, wedge):
    """`testudo run` with its dashboard: click, uncheck, then read the recorder's run.mcap."""
    from playwright.sync_api import expect

    _sc, path = wedge
    run_id, out, hub_port = "browser", tmp_path / "run", free_port()
    launcher = subprocess.Popen(
        [sys.executable, "-P", "-m", "testudo", "run", str(path), "--pace", str(PACE_HZ),
         "--out", str(out), "--run-id", run_id, "--port", str(hub_port), "--quiet"],
        # as a user runs it: per-run credentials and access control on (the dashboard's
        # commands must pass the router's ACL)
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    ep = None
    try:
        url = next(ln for ln in launcher.stdout if ln.startswith("dashboard: http")).split()[1]
        cli_cred = security.client_config_from_file(out / "credentials" / "cli.cred")
        ep = open_session(Endpoints(connect=(f"tcp/127.0.0.1:{hub_port}",), config=cli_cred))
        watch = ProxyWatch(ep, run_id)
        page = browser.new_page(viewport={"width": 1400, "height": 1100})
        # software WebGL on a loaded machine: an animation frame can take seconds, and
        # playwright waits for two of them before a click
        page.set_default_timeout(UI_TIMEOUT_MS)
        page.goto(url)
        box = page.get_by_label("DoS on agent 3")
        expect(box).to_be_visible(timeout=UI_TIMEOUT_MS)
        # The agents are drawn: follower-blue markers appear in the rendered scene.
        deadline = time.monotonic() + UI_TIMEOUT_MS / 1000
        while blue_pixels(page.screenshot()) < 50:
            assert time.monotonic() < deadline, "no follower marker on screen"
        box.check()
        applied = watch.wait_applied(lambda c: c.get("mode") == "force")
        watch.wait_step(applied + 30)
        if os.environ.get("TESTUDO_SCREENSHOT"):
            save_screenshot(page, Path(os.environ["TESTUDO_SCREENSHOT"]))
        # A second browser joining late sees the same state.
        late = browser.new_page()
        late.set_default_timeout(UI_TIMEOUT_MS)
        late.goto(url)
        expect(late.get_by_label("DoS on agent 3")).to_be_checked(timeout=UI_TIMEOUT_MS)
        late.close()  # a closed tab changes nothing
        box.uncheck()
        released = watch.wait_applied(lambda c: c.get("mode") == "auto")
        watch.wait_step(released + 10)
        watch.close()
    finally:
        if ep is not None:
            ep.close()
        launcher.send_signal(signal.SIGINT)  # the launcher stops every child in order
        launcher.wait(timeout=60)
    steps, records = read_log(out / "run.mcap", run_id)
    cmds = [(r["step"], r["command"]) for r in records]
    assert cmds == [
        (applied, {"op": "agent", "agent": 3, "mode": "force"}),
        (released, {"op": "agent", "agent": 3, "mode": "auto"}),
    ]
    hit = sorted(k for k, att in steps.items() if 3 in att)
    assert hit == list(range(applied, released)), (applied, released, hit[:5], hit[-5:])
    assert all(att in ([], [3]) for att in steps.values())  # nobody else, alpha = 0


class ProxyWatch:
    """Follows a run's proxy steps and applied attack commands over Zenoh."""

    def __init__(self, session, run_id: str) -> None:
        self.step, self.applied = -1, []
        self.cond = threading.Condition()

        def on_step(s):
            with self.cond:
                self.step = max(self.step, json.loads(s.payload.to_bytes())["step"])
                self.cond.notify_all()

        def on_applied(s):
            obj = json.loads(s.payload.to_bytes())
            with self.cond:
                self.applied.append((obj["step"], obj.get("command", {})))
                self.cond.notify_all()

        self.subs = [
            session.declare_subscriber(names.proxy_step(run_id), on_step),
            session.declare_subscriber(names.applied(run_id, "proxy"), on_applied),
        ]

    def wait_step(self, k: int, timeout: float = 30.0) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: self.step >= k, timeout), (self.step, k)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()

    def wait_applied(self, match, timeout: float = 30.0) -> int:
        """The step at which the first applied command satisfying `match` took effect."""

        def found():
            return next((k for k, c in self.applied if match(c)), None)

        with self.cond:
            assert self.cond.wait_for(lambda: found() is not None, timeout), self.applied
            return found()
