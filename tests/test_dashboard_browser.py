"""The dashboard in real headless Chromium (Debian's, driven by playwright; no browser download).

A stand-in for the runtime (`testudo run` is not on main yet) steps the agent cores at a fixed
pace in lockstep, takes attack commands from names.attack_control at step boundaries as the
proxy does, records them on names.applied(run, "proxy") with their step, publishes states and
proxy steps, and writes every message into an MCAP log with network/mcap_log. The dashboard is
its own `testudo dashboard` process. The test clicks `DoS on agent 3`, unchecks it later, and
reads the log back.

Set TESTUDO_SCREENSHOT=docs/figures/dashboard.png to store the screenshot taken during the attack.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from agents.core import AgentCore
from network import codec, names
from network.dos import AttackModel, CommandError
from network.mcap_log import McapLog
from network.session import Endpoints, free_port, open_session, reliable_publisher
from testudo.scenario import parse_scenario

pytestmark = [pytest.mark.browser, pytest.mark.zenoh]
ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
PACE_HZ = 20.0


class StandInRun(threading.Thread):
    """Lockstep run of `scenario` at PACE_HZ: proxy semantics for attack commands, MCAP log."""

    def __init__(self, session, run_id: str, scenario, mcap: Path) -> None:
        super().__init__(name="stand-in-run")
        self.sc, self.run_id = scenario, run_id
        self.cores = [AgentCore(scenario, i) for i in scenario.agent_ids]
        self.model = AttackModel(scenario)
        self.commands: queue.Queue[bytes] = queue.Queue()
        self.stop = threading.Event()
        self.step = -1
        self.applied: list[tuple[int, dict]] = []  # (step, command) as applied
        self.stepped = threading.Condition()
        self.log = McapLog(mcap, scenario_text=scenario.text, run_info={"run_id": run_id})
        self.pubs = {
            k: reliable_publisher(session, k)
            for k in [names.proxy_step(run_id), names.applied(run_id, "proxy")]
            + [names.state(run_id, i) for i in scenario.agent_ids]
        }
        self.sub = session.declare_subscriber(
            names.attack_control(run_id), lambda s: self.commands.put(s.payload.to_bytes())
        )
        self.t_ns = time.time_ns()

    def put(self, key: str, obj: dict) -> None:
        payload = codec.encode(obj)
        self.pubs[key].put(payload)
        self.t_ns += 1
        self.log.write(key, payload, self.t_ns)

    def run(self) -> None:
        k, period = 0, 1.0 / PACE_HZ
        next_t = time.monotonic()
        while not self.stop.is_set():
            while not self.commands.empty():  # commands apply at the step boundary
                msg = {"step": k}
                try:
                    msg["command"] = self.model.apply(codec.decode(self.commands.get()))
                    self.applied.append((k, msg["command"]))
                except (codec.CodecError, CommandError) as exc:
                    msg["error"] = str(exc)
                self.put(names.applied(self.run_id, "proxy"), msg)
            packets = {c.id: c.sense() for c in self.cores}
            decision = self.model.decide(k)
            lost = set(decision.dropped_edges)
            records = [
                c.act({j: packets[j] for j, _ in c.neighbours if (j, c.id) not in lost})
                for c in self.cores
            ]
            for c in self.cores:
                c.advance()
            self.put(
                names.proxy_step(self.run_id),
                codec.step_msg(decision, len(self.sc.edges), len(self.sc.edges) - len(lost),
                               link=False),
            )  # fmt: skip
            for r in records:
                self.put(names.state(self.run_id, r.agent), codec.state_msg(r))
            with self.stepped:
                self.step = k
                self.stepped.notify_all()
            k += 1
            next_t += period
            self.stop.wait(max(0.0, next_t - time.monotonic()))  # the pace, not a sync

    def wait_step(self, k: int, timeout: float = 30.0) -> None:
        with self.stepped:
            assert self.stepped.wait_for(lambda: self.step >= k, timeout), (self.step, k)

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=10)
        self.sub.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        self.log.close()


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


def test_click_dos_on_agent_3_attacks_it_until_unchecked(tmp_path, wedge):
    from playwright.sync_api import expect, sync_playwright

    sc, path = wedge
    run_id = "browser"
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(Endpoints(listen=(ep,), mode="router"))
    session = open_session(Endpoints(connect=(ep,)))
    run = StandInRun(session, run_id, sc, tmp_path / "run.mcap")
    dash = subprocess.Popen(
        [sys.executable, "-m", "testudo.cli", "dashboard", "--connect", ep, "--run-id", run_id,
         "--scenario", str(path), "--port", "0"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        url = dash.stdout.readline().strip().split(" ", 1)[1]
        run.start()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.goto(url)
            box = page.get_by_label("DoS on agent 3")
            expect(box).to_be_visible(timeout=30_000)
            run.wait_step(20)
            # The agents are drawn: follower-blue markers appear in the rendered scene.
            deadline = time.monotonic() + 30
            while blue_pixels(page.screenshot()) < 50:
                assert time.monotonic() < deadline, "no follower marker on screen"
            box.check()
            applied = wait_applied(run, lambda c: c.get("mode") == "force")
            run.wait_step(applied + 30)
            if os.environ.get("TESTUDO_SCREENSHOT"):
                save_screenshot(page, Path(os.environ["TESTUDO_SCREENSHOT"]))
            # A second browser joining late sees the same state.
            late = browser.new_page()
            late.goto(url)
            expect(late.get_by_label("DoS on agent 3")).to_be_checked(timeout=30_000)
            late.close()  # a closed tab changes nothing
            box.uncheck()
            released = wait_applied(run, lambda c: c.get("mode") == "auto")
            run.wait_step(released + 10)
            browser.close()
    finally:
        run.close()
        dash.terminate()
        dash.wait(timeout=15)
        session.close()
        router.close()
    steps, records = read_log(tmp_path / "run.mcap", run_id)
    cmds = [(r["step"], r["command"]) for r in records]
    assert cmds == [
        (applied, {"op": "agent", "agent": 3, "mode": "force"}),
        (released, {"op": "agent", "agent": 3, "mode": "auto"}),
    ]
    hit = sorted(k for k, att in steps.items() if 3 in att)
    assert hit == list(range(applied, released)), (applied, released, hit[:5], hit[-5:])
    assert all(att in ([], [3]) for att in steps.values())  # nobody else, alpha = 0


def wait_applied(run: StandInRun, match, timeout: float = 30.0) -> int:
    """The step at which the stand-in applied the command matching `match`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        hits = [k for k, c in run.applied if match(c)]
        if hits:
            return hits[0]
        run.wait_step(run.step + 1)
    raise AssertionError("command never applied")
