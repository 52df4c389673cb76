"""The dashboard without a browser: fed over Zenoh by a small publisher, read through handles."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from conftest import ROOT, wait_for

from testudo.agents.dos import effective_attack_rate
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.simulate import run_once
from testudo.agents.theory import check_theorem1
from testudo.dashboard.app import DashboardApp
from testudo.dashboard.scene import DELIVERED, DROPPED, camera_sees
from testudo.dashboard.sentences import command_sentence
from testudo.logformat import names
from testudo.model.errors import EndpointError
from testudo.model.messages import (
    Applied,
    Enable,
    Message,
    Pace,
    Pause,
    Resume,
    SetAttack,
    SetMode,
    StateBatch,
    StepOnce,
    StopAll,
    Tick,
    encode,
)
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.proxy import step_record
from testudo.network.role import fetch_scenario, scenario_reply
from testudo.network.session import Endpoints, free_port, open_session, reliable_publisher

pytestmark = pytest.mark.zenoh
PAPER = ROOT / "scenarios" / "paper-example-1.toml"

# Planar integrators (A = I): any offset is a feasible formation, the view is position.
PLANAR = """
name = "planar"
[run]
steps = 30
dt = 0.1
seed = 7
[dynamics]
A = [[1.0, 0.0], [0.0, 1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
C = [[1.0, 0.0], [0.0, 1.0]]
Q = [[1e-4, 0.0], [0.0, 1e-4]]
R = [[1e-4, 0.0], [0.0, 1e-4]]
[leader]
x0 = [0.0, 0.0]
input = [0.1, 0.0]
[[followers]]
x0 = [-1.0, 1.0]
gain = [[0.3, 0.0], [0.0, 0.3]]
offset = [-1.0, 1.0]
[[followers]]
x0 = [-1.0, -1.0]
gain = [[0.3, 0.0], [0.0, 0.3]]
offset = [-1.0, -1.0]
[topology]
edges = [[0, 1], [1, 2]]
[attack]
probability = 0.5
max_burst = 2
[view]
position = [0, 1]
"""


@pytest.fixture(scope="module")
def net():
    """A router and two clients on it: `dash` for the dashboard, `feed` for the test."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(Endpoints(listen=(ep,), mode="router"))
    dash = open_session(Endpoints(connect=(ep,)))
    feed = open_session(Endpoints(connect=(ep,)))
    try:
        yield ep, dash, feed
    finally:
        feed.close()
        dash.close()
        router.close()


def matched_publisher(session, key: str, timeout: float = 30.0):
    """A reliable publisher, once the router has told it of a subscriber (declarations travel
    asynchronously, and a client drops a put that no subscriber it knows of matches); one that
    never matches is returned at the deadline (its puts then go nowhere, as they would)."""
    pub = reliable_publisher(session, key)
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)  # polling a status with a deadline, not synchronisation
    return pub


class Feeder:
    """Publishes a simulated run as the runtime would: states and proxy steps."""

    def __init__(self, session, run_id: str) -> None:
        self.session, self.run_id, self.pubs = session, run_id, {}

    def put(self, key: str, msg: Message | dict) -> None:
        if key not in self.pubs:
            self.pubs[key] = matched_publisher(self.session, key)  # BLOCK: none dropped
        self.pubs[key].put(encode(msg) if isinstance(msg, Message) else json.dumps(msg).encode())

    def run(self, scenario):
        def on_step(rec):
            everyone = names.process_name(r.agent for r in rec.states)  # one packed process
            self.put(names.states(self.run_id, everyone), StateBatch(rec.step, list(rec.states)))
            step = step_record(rec.decision, rec.inboxes, link=False, missing=[])
            self.put(names.proxy_step(self.run_id), step)

        return run_once(scenario, on_step=on_step)

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()


def fed_and_drawn(app: DashboardApp, feeder: Feeder, scenario):
    traj = feeder.run(scenario)
    expected = scenario.run.steps * (len(scenario.agents) + 1)
    assert wait_for(lambda: app.store.messages >= expected), app.store.messages
    assert app.wait_drawn(app.store.version, 10.0)
    return traj


class Commands:
    """Collects the commands published on one key, in order."""

    def __init__(self, session, key: str) -> None:
        self.q: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(
            key, lambda s: self.q.put(json.loads(s.payload.to_bytes()))
        )

    def take(self, n: int, timeout: float = 5.0) -> list[dict]:
        return [self.q.get(timeout=timeout) for _ in range(n)]


def test_speed_heading_run_is_drawn_as_computed(net):
    _ep, dash, feed = net
    sc = load_scenario(PAPER).with_overrides(steps=40)
    feeder = Feeder(feed, "sh")
    with DashboardApp(sc, "sh", dash, port=0) as app:
        assert app.frame.value == "Leader"  # rho(A) = 1.118 > 1
        app.frame.value = "World"
        try:
            traj = fed_and_drawn(app, feeder, sc)
        finally:
            feeder.close()
        # Independent forward-Euler integration of (speed, heading) from (0, -i).
        dt, v, th = sc.run.dt, traj.x[:, :, 0], traj.x[:, :, 1]
        steps = np.stack([v * np.cos(th), v * np.sin(th)], axis=-1)[:-1].sum(axis=0) * dt
        for i in sc.agent_ids:
            want = app.scene.to_scene(np.array([0.0, -float(i)]) + steps[i])
            np.testing.assert_allclose(np.asarray(app.scene.markers[i].position)[:2], want)
            assert app.scene.markers[i].visible
        # no positional offsets for speed_heading in the World frame
        assert not any(h.visible for h in app.scene.shape.values())
        assert app.scene.labels[0].text == "leader 0" and app.scene.labels[3].text == "agent 3"
        # Plots: every step of x and the consensus error (Definition 1), attack share behind.
        t = np.arange(40) * dt
        data = app.plots.components[1].data
        np.testing.assert_allclose(data[0], t)
        for a in sc.agent_ids:
            np.testing.assert_allclose(data[1 + a], traj.x[:, a, 1])
        np.testing.assert_allclose(data[-1], traj.attacked[:, 1:].mean(axis=1))
        err = app.plots.error.data
        np.testing.assert_allclose(err[1], consensus_error(traj.z, offsets_of(sc)), rtol=1e-12)
        # Graph of the last step: exactly the in-edges of attacked receivers are red.
        attacked = set(np.flatnonzero(traj.attacked[-1]))
        colours = np.asarray(app.scene.graph.colors)
        for e, edge in enumerate(sc.edges):
            want = DROPPED if edge.receiver in attacked else DELIVERED
            assert tuple(colours[e]) == want, (edge, attacked)
        status = app.status.content
        assert "`sh`" in status and "**step** 39 / 40" in status
        assert f"effective {effective_attack_rate(0.6, 2):.3f}" in status
        check = check_theorem1(sc)  # the printed example fails Theorem 1
        assert f"**Theorem 1** fails (rho(A_x) {check.rho_closed_loop:.3f}" in status
        assert f"measured {traj.attacked[:, 1:].mean():.3f}" in status


def test_position_view_draws_markers_and_formation_shape(net):
    _ep, dash, feed = net
    sc = parse_scenario(PLANAR, "planar.toml")
    feeder = Feeder(feed, "pos")
    with DashboardApp(sc, "pos", dash, port=0) as app:
        try:
            traj = fed_and_drawn(app, feeder, sc)
        finally:
            feeder.close()
        last = traj.x[-1]
        for i in sc.agent_ids:
            np.testing.assert_allclose(np.asarray(app.scene.markers[i].position)[:2], last[i])
        for a in sc.agents[1:]:
            want = last[0] + a.offset
            np.testing.assert_allclose(np.asarray(app.scene.shape[a.id].position)[:2], want)
        # The trail ends at the marker and holds the last steps in order.
        trail = np.asarray(app.scene.trails[2].points)
        np.testing.assert_allclose(trail[-1, 1, :2], last[2], rtol=1e-6)
        np.testing.assert_allclose(
            trail[0, 0, :2], traj.x[-41 if len(traj.x) > 40 else 0, 2], rtol=1e-6
        )


def test_controls_publish_exactly_the_commands(net):
    _ep, dash, feed = net
    sc = load_scenario(PAPER)
    attack = Commands(feed, names.attack_control("ctl"))
    clock = Commands(feed, names.clock_control("ctl"))
    with DashboardApp(sc, "ctl", dash, port=0) as app:
        c = app.controls
        assert sorted(b.label for b in c.dos.values()) == [f"DoS on agent {i}" for i in range(1, 7)]
        c.dos[3].value = True
        c.dos[3].value = False
        c.probability.value = 0.25
        c.max_burst.value = 4
        assert attack.take(4) == [
            {"op": "agent", "agent": 3, "mode": "force"},
            {"op": "agent", "agent": 3, "mode": "auto"},
            {"op": "set", "probability": 0.25},
            {"op": "set", "max_burst": 4},
        ]
        # Stop all clears the boxes without sending "auto"; the next force re-arms first.
        c.dos[5].value = True
        for cb in c.stop_all_button._impl.update_cb:
            cb(None)
        assert c.dos[5].value is False
        c.dos[2].value = True
        assert attack.take(4) == [
            {"op": "agent", "agent": 5, "mode": "force"},
            {"op": "stop_all"},
            {"op": "enable"},
            {"op": "agent", "agent": 2, "mode": "force"},
        ]
        assert attack.q.empty()
        for button in (c.pause_button, c.resume_button, c.step_button):
            for cb in button._impl.update_cb:
                cb(None)
        c.pace.value = 0.0
        assert clock.take(4) == [
            {"op": "pause"},
            {"op": "resume"},
            {"op": "step"},
            {"op": "pace", "hz": 0.0},
        ]
    attack.sub.undeclare()
    clock.sub.undeclare()


def test_applied_commands_show_in_controls_without_echo(net):
    _ep, dash, feed = net
    sc = load_scenario(PAPER)
    attack = Commands(feed, names.attack_control("mir"))
    clock = Commands(feed, names.clock_control("mir"))
    feeder = Feeder(feed, "mir")
    with DashboardApp(sc, "mir", dash, port=0) as app:
        feeder.put(
            names.applied("mir", "proxy"),
            {"step": 5, "command": {"op": "agent", "agent": 4, "mode": "force"}},
        )
        feeder.put(
            names.applied("mir", "proxy"), {"step": 6, "command": {"op": "set", "probability": 0.3}}
        )
        feeder.put(names.applied("mir", "clock"), {"step": 6, "command": {"op": "pace", "hz": 30}})
        feeder.put(names.applied("mir", "clock"), {"step": 7, "command": {"op": "pause"}})
        assert wait_for(lambda: app.store.messages >= 4)
        assert app.wait_drawn(app.store.version, 5.0)
        assert app.controls.dos[4].value is True
        assert app.controls.probability.value == pytest.approx(0.3)
        assert app.controls.pace.value == pytest.approx(30.0)
        assert "**clock** paused" in app.status.content and "| 4 | force |" in app.status.content
        assert "- step 5: DoS forced on agent 4\n" in app.status.content
        assert "- step 6: attack probability set to 0.3\n" in app.status.content
        assert "- step 6: pace set to 30 Hz\n- step 7: clock paused" in app.status.content
        # A command sent now is the first thing on the wire: the mirroring sent nothing.
        app.controls.dos[1].value = True
        assert attack.take(1) == [{"op": "agent", "agent": 1, "mode": "force"}]
        assert attack.q.empty() and clock.q.empty()
    feeder.close()
    attack.sub.undeclare()
    clock.sub.undeclare()


def test_fast_run_keeps_every_message_and_drops_frames(net):
    _ep, dash, feed = net
    sc = load_scenario(PAPER).with_overrides(steps=400)
    feeder = Feeder(feed, "fast")
    with DashboardApp(sc, "fast", dash, port=0, fps=10.0) as app:
        t0 = time.monotonic()
        try:
            fed_and_drawn(app, feeder, sc)
        finally:
            feeder.close()
        took = time.monotonic() - t0
        snap = app.store.snapshot()
        assert list(snap.steps) == list(range(400))
        assert not np.isnan(snap.x).any() and snap.has_proxy.all()
        # At most one frame per 1/fps (+1 for the last), far fewer than the 400 steps.
        assert 1 <= app.frames <= took * 10.0 + 2, (app.frames, took)
        assert app.failed_frames == 0


def test_close_frees_the_web_port(net):
    _ep, dash, _feed = net
    app = DashboardApp(load_scenario(PAPER), "port", dash, port=0)
    port = app.port
    with urllib.request.urlopen(app.url, timeout=5) as r:
        assert r.status == 200
    app.close()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_fetch_scenario_from_the_run_and_timeout(net):
    _ep, dash, feed = net
    text = PAPER.read_text()
    q = feed.declare_queryable(
        names.scenario_key("fetch"),
        lambda query: query.reply(query.key_expr, scenario_reply(parse_scenario(text, "p.toml"))),
    )
    try:
        sc = fetch_scenario(dash, "fetch", timeout=5.0)
        assert sc.name == "paper-example-1" and len(sc.agents) == 7
    finally:
        q.undeclare()
    with pytest.raises(EndpointError, match=r"run none: no scenario served.*--scenario FILE"):
        fetch_scenario(dash, "none", timeout=0.5)


def test_command_serves_prints_url_declares_token_and_stops(net):
    ep, _dash, feed = net
    text = PAPER.read_text()
    up = threading.Event()
    token = feed.liveliness().declare_subscriber(
        names.alive("cmd", "dashboard"),
        lambda s: up.set() if s.kind == s.kind.PUT else None,
        history=True,
    )
    reply = scenario_reply(parse_scenario(text, "p.toml"))
    q = feed.declare_queryable(
        names.scenario_key("cmd"), lambda query: query.reply(query.key_expr, reply)
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-P",
            "-m",
            "testudo.frontend.cli",
            "dashboard",
            "--connect",
            ep,
            "--run-id",
            "cmd",
            "--port",
            "0",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith("dashboard: http://127.0.0.1:"), line
        assert up.wait(10.0)
        with urllib.request.urlopen(line.split(" ", 1)[1], timeout=5) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        q.undeclare()
        token.undeclare()


def test_command_refuses_a_bad_run_id():
    out = subprocess.run(
        [sys.executable, "-m", "testudo", "dashboard", "--run-id", "no/slash"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert out.returncode == 2
    assert "--run-id" in out.stderr and "letters, digits" in out.stderr


@pytest.mark.parametrize(
    ("applied", "sentence"),
    [
        (Applied(393, SetMode(3, "force")), "step 393: DoS forced on agent 3"),
        (Applied(4, SetMode(2, "auto")), "step 4: agent 2 back to the scenario's attacks"),
        (Applied(4, SetMode(2, "off")), "step 4: attacks off for agent 2"),
        (
            Applied(9, SetAttack(probability=0.25, max_burst=3)),
            "step 9: attack probability set to 0.25, max burst set to 3",
        ),
        (Applied(1, StopAll()), "step 1: every attack stopped"),
        (Applied(2, Enable()), "step 2: attacks enabled again"),
        (Applied(3, Pause()), "step 3: clock paused"),
        (Applied(3, Resume()), "step 3: clock resumed"),
        (Applied(3, StepOnce()), "step 3: one step while paused"),
        (Applied(5, Pace(0.0)), "step 5: pace set to as fast as lockstep"),
        (Applied(5, Pace(12.5)), "step 5: pace set to 12.5 Hz"),
        (
            Applied(6, error="hz: -1 is not a number >= 0", raw='{"op":"pace","hz":-1}'),
            'step 6: refused `{"op":"pace","hz":-1}`: hz: -1 is not a number >= 0',
        ),
    ],
)
def test_commands_read_as_sentences(applied, sentence):
    assert command_sentence(applied) == sentence


def _sees_every_agent(app: DashboardApp, aspect: float = 1400 / 1100) -> bool:
    cam = app.server.initial_camera
    pts = [np.asarray(m.position, float) for m in app.scene.markers.values()]
    seen = camera_sees(
        np.array(pts), position=cam.position, look_at=cam.look_at, fov=cam.fov,
        aspect=aspect, near=cam.near, far=cam.far,
    )  # fmt: skip
    return bool(seen.all())


def test_leader_frame_draws_the_formation_relative_to_agent_0(net):
    _ep, dash, feed = net
    sc = load_scenario(PAPER).with_overrides(steps=60)
    feeder = Feeder(feed, "lead")
    with DashboardApp(sc, "lead", dash, port=0) as app:
        try:
            traj = fed_and_drawn(app, feeder, sc)
        finally:
            feeder.close()
        assert app.frame.value == "Leader"
        d = traj.x[-1] - traj.x[-1, 0]  # speed and heading differences, an independent sum
        for i in sc.agent_ids:
            got = app.scene.to_scene(d[i, [0, 1]])
            np.testing.assert_allclose(np.asarray(app.scene.markers[i].position)[:2], got)
        for a in sc.agents[1:]:  # the desired shape: f_i itself
            want = app.scene.to_scene(a.offset[[0, 1]])
            np.testing.assert_allclose(np.asarray(app.scene.shape[a.id].position)[:2], want)
        status = app.status.content
        assert "**frame** Leader: positions relative to agent 0" in status
        assert "grows without bound (rho(A) = 1.118)" in status
        assert _sees_every_agent(app)
        # per-follower formation error (log) and the attacked strip, against the trajectory
        e = app.plots.formation.data
        want = ((traj.z[:, 1:] - traj.z[:, :1] - offsets_of(sc)[1:]) ** 2).sum(axis=2)
        for f in range(sc.n_followers):
            np.testing.assert_allclose(e[1 + f], want[:, f], rtol=1e-12)
        strip = app.plots.strip.data
        for f in range(sc.n_followers):
            np.testing.assert_array_equal(strip[1 + f], f + 1 + 0.7 * traj.attacked[:, f + 1])
        assert app.plots.formation.scales["y"] == {"distr": 3}  # log10 in uPlot


def test_world_is_the_default_for_a_bounded_leader(net):
    _ep, dash, _feed = net
    sc = parse_scenario(PLANAR, "planar")
    with DashboardApp(sc, "w", dash, port=0) as app:
        assert app.frame.value == "World"


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "scenarios").glob("paper*.toml")))
def test_paper_scenarios_keep_every_agent_in_view_at_step_500(net, name):
    _ep, dash, feed = net
    sc = load_scenario(ROOT / "scenarios" / f"{name}.toml").with_overrides(steps=501)
    feeder = Feeder(feed, f"v{len(name)}")
    with DashboardApp(sc, f"v{len(name)}", dash, port=0) as app:
        try:
            fed_and_drawn(app, feeder, sc)
        finally:
            feeder.close()
        assert app.scene.shown_step == 500 and app.frame.value == "Leader"
        pos = np.array([m.position for m in app.scene.markers.values()])
        assert np.isfinite(pos).all() and np.abs(pos).max() < 1e6  # float32-safe in WebGL
        assert _sees_every_agent(app)


def test_clock_panel_shows_the_real_pace(net):
    _ep, dash, feed = net
    sc = parse_scenario(PLANAR, "planar")
    feeder = Feeder(feed, "pace")
    with DashboardApp(sc, "pace", dash, port=0) as app:
        assert app.controls.pace.value == 10.0
        feeder.put(names.clock_tick("pace"), Tick(3, 20.0))
        assert wait_for(lambda: app.pace_hz == 20.0)
        # a frame drawn after the tick (pace_hz is set a moment before the store's version)
        assert wait_for(lambda: "**pace** 20 steps/s · measured" in app.status.content)
        assert app.controls.pace.value == 20.0  # the slider starts at the real value
        feeder.put(names.clock_tick("pace"), Tick(4))  # hz left out: unpaced
        assert wait_for(lambda: app.pace_hz == 0.0), app.pace_hz
        assert wait_for(lambda: "**pace** as fast as lockstep" in app.status.content)
    feeder.close()


def test_fault_model_controls_publish_and_mirror(net):
    _ep, dash, feed = net
    text = (
        PAPER.read_text() + "\n[[attack.markov]]\np = 0.1\nr = 0.5\n[[attack.delay]]\nsteps = 2\n"
    )
    sc = parse_scenario(text, "models.toml")
    attack = Commands(feed, names.attack_control("fm"))
    feeder = Feeder(feed, "fm")
    with DashboardApp(sc, "fm", dash, port=0) as app:
        mc = app.model_controls
        assert sorted(mc.switch) == ["delay[0]", "markov[0]"]
        assert sorted(mc.params["markov[0]"]) == ["loss_bad", "loss_good", "p", "r"]
        mc.switch["markov[0]"].value = False
        mc.params["markov[0]"]["p"].value = 0.3
        mc.params["delay[0]"]["steps"].value = 1.0
        assert attack.take(3) == [
            {"op": "model", "model": "markov[0]", "on": False},
            {"op": "tune", "model": "markov[0]", "values": {"p": 0.3}},
            {"op": "tune", "model": "delay[0]", "values": {"steps": 1.0}},
        ]
        # from elsewhere (testudo attack --model): shown, not sent back
        feeder.put(
            names.applied("fm", "proxy"),
            {"step": 9, "command": {"op": "tune", "model": "markov[0]", "values": {"r": 0.25}}},
        )
        feeder.put(
            names.applied("fm", "proxy"),
            {"step": 9, "command": {"op": "model", "model": "markov[0]", "on": True}},
        )
        assert wait_for(lambda: app.store.messages >= 2)
        assert app.wait_drawn(app.store.version, 5.0)
        assert mc.params["markov[0]"]["r"].value == pytest.approx(0.25)
        assert mc.switch["markov[0]"].value is True
        assert "- step 9: model markov[0] set to r = 0.25\n" in app.status.content
        assert "- step 9: model markov[0] switched on for all its receivers" in app.status.content
        assert attack.q.empty()
    feeder.close()
    attack.sub.undeclare()


def test_deception_controls_publish_and_mirror(net):
    _ep, dash, feed = net
    text = PAPER.read_text() + (
        "\n[[attack.inject]]\ntargets = [4]\nvalue = [0.0, 0.0]\n"
        "[[attack.replay]]\nsenders = [2]\ncapture = [5, 10]\nstart = 20\n"
    )
    sc = parse_scenario(text, "deceive.toml")
    attack = Commands(feed, names.attack_control("dc"))
    feeder = Feeder(feed, "dc")
    with DashboardApp(sc, "dc", dash, port=0) as app:
        mc = app.model_controls
        assert sorted(mc.switch) == ["inject[0]", "replay[0]"]
        assert sorted(mc.params["inject[0]"]) == ["probability", "value[0]", "value[1]"]
        mc.params["inject[0]"]["value[0]"].value = 0.5  # "inject +0.5 on agent 4 now"
        mc.switch["replay[0]"].value = False
        assert attack.take(2) == [
            {"op": "tune", "model": "inject[0]", "values": {"value[0]": 0.5}},
            {"op": "model", "model": "replay[0]", "on": False},
        ]
        feeder.put(
            names.applied("dc", "proxy"),
            {"step": 4, "command": {"op": "tune", "model": "inject[0]",
                                    "values": {"probability": 0.25, "value[0]": 0.5}}},
        )  # fmt: skip
        assert wait_for(lambda: app.store.messages >= 1)
        assert app.wait_drawn(app.store.version, 5.0)
        assert mc.params["inject[0]"]["probability"].value == pytest.approx(0.25)
        assert mc.params["inject[0]"]["value[0]"].value == pytest.approx(0.5)
        assert attack.q.empty()
    feeder.close()
    attack.sub.undeclare()


def test_the_partition_button_publishes_a_cut_of_the_chosen_host(net):
    """A scenario with [[hosts]] gets a Hosts folder; its button sends Cut(host, ms) to the
    launcher (names.hosts_control), as `testudo attack --partition` does."""
    _ep, dash, feed = net
    hosts = ('\n[[hosts]]\nname = "ground"\nagents = [0]\n[[hosts]]\nname = "wing-a"\n'
             'agents = [1, 2, 3]\n[[hosts]]\nname = "wing-b"\nagents = [4, 5, 6]\n')  # fmt: skip
    sc = parse_scenario(load_scenario(PAPER).text + hosts, "hosts.toml")
    got = Commands(feed, names.hosts_control("cut"))
    with DashboardApp(sc, "cut", dash, port=0) as app:
        hc = app.host_controls
        assert hc.host.value == "wing-b" and list(hc.host.options) == ["wing-a", "wing-b"]
        hc.host.value = "wing-a"
        hc.ms.value = 250.0
        for cb in hc.button._impl.update_cb:
            cb(None)
        assert got.take(1) == [{"op": "partition", "host": "wing-a", "ms": 250.0}]
    with DashboardApp(load_scenario(PAPER), "nohosts", dash, port=0) as app:
        assert app.host_controls is None
    got.sub.undeclare()
