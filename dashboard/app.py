"""The live dashboard of one run: a viser server fed over Zenoh, drawn at a steady frame rate.

Zenoh callbacks only decode and store (dashboard/store.py); a render thread draws the newest
snapshot every 1/fps seconds when something changed and skips the frames in between, so a fast
run is never slowed by drawing. Scene and GUI live at server level: every browser sees the same
state, a late joiner gets the current scene, a closed tab changes nothing. A real-time run's
fates and agent steps feed the Timing panel (dashboard/timing.py) the same way.
"""

from __future__ import annotations

import collections
import contextlib
import sys
from collections.abc import Callable

import viser
import zenoh

from testudo.dashboard.controls import Controls
from testudo.dashboard.frames import FramedApp, FrameLoop
from testudo.dashboard.host_controls import host_controls
from testudo.dashboard.model_controls import ModelControls
from testudo.dashboard.plots import LivePlots
from testudo.dashboard.realtime_controls import RealtimeControls
from testudo.dashboard.scene import FRAMES, FormationScene, default_frame, follow, leader_grows
from testudo.dashboard.status import horizon_step, render_status, theorem1_verdict
from testudo.dashboard.store import LiveStore, Snapshot
from testudo.dashboard.timing import TimingTally, render_timing
from testudo.logformat import names
from testudo.model.errors import MessageError
from testudo.model.messages import (
    AgentStep,
    Applied,
    Event,
    Message,
    Pace,
    PacketFate,
    Pause,
    ProxyStep,
    Resume,
    SetAttack,
    SetMode,
    StateBatch,
    StopAll,
    Tick,
    decode,
    encode,
)
from testudo.network.session import reliable_publisher


def add_frame_control(gui: viser.GuiApi, scenario) -> viser.GuiDropdownHandle:
    """The `Frame` dropdown (World / Leader), Leader by default when rho(A) > 1."""
    return gui.add_dropdown("Frame", FRAMES, initial_value=default_frame(scenario))


def frame_note(scenario, frame: str, scene: FormationScene) -> str:
    """The status line of the frame: which one, why it is the default, the scene's scale."""
    rho = leader_grows(scenario)
    if frame == "Leader":
        note = "**frame** Leader: positions relative to agent 0"
        view = scenario.view
        if view is not None and view.kind == "speed_heading":
            note += " (x_i - x_0 in speed and heading)"
    else:
        note = "**frame** World"
    if rho is not None:
        note += f" · the leader's state grows without bound (rho(A) = {rho:.3f})"
    if scene.unit != 1.0 or scene.origin.any():
        o = scene.origin + 0.0  # no "-0"
        note += f" · 1 grid cell = {scene.unit:.0e}, centred on ({o[0]:.3g}, {o[1]:.3g})"
    return note


def _start_server(host: str, port: int) -> viser.ViserServer:
    """The dashboard's viser server on `host`:`port` (0: a free port), its banner kept off
    stdout, which is for the URL line."""
    with contextlib.redirect_stdout(sys.stderr):  # viser prints it whatever `verbose` says
        server = viser.ViserServer(host=host, port=port, label="testudo", verbose=False)
    server.gui.configure_theme(control_width="large")
    return server


class DashboardApp(FramedApp):
    """Dashboard of run `run_id` of `scenario`, on `session` (a client of the run's router)."""

    def __init__(
        self,
        scenario,
        run_id: str,
        session: zenoh.Session,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        fps: float = 20.0,
        history: int = 2000,
        pace_hz: float = 10.0,
    ) -> None:
        self.scenario, self.run_id, self.fps = scenario, run_id, fps
        self.store = LiveStore(scenario, history=history)
        self.timing = TimingTally(scenario, history=history)  # real time: fates, agent steps
        self.server = _start_server(host, port)
        self._add_gui(session, pace_hz)
        self.verdict = theorem1_verdict(scenario)
        self.horizon = horizon_step(scenario)
        self.modes = {a.id: "auto" for a in scenario.agents[1:]}
        self.clock_state = "running"
        self.pace_hz: float | None = None  # as the clock last reported it (ticks, applied)
        self._pace_shown = False  # the slider was set from the clock's first report
        self._applied_seen = 0
        self.faults: collections.deque[str] = collections.deque(maxlen=6)  # names.events
        self._frames: FrameLoop[Snapshot] = FrameLoop(
            "dashboard",
            fps,
            current=lambda: self.store.version,
            take=self._take_snapshot,
            draw=self.draw,
        )
        self._subs = self._subscribe(session)
        # Declared only now that the subscribers exist: a launcher waiting on it loses nothing.
        self._token = session.liveliness().declare_token(names.alive(run_id, "dashboard"))
        self._frames.start()

    def _add_gui(self, session: zenoh.Session, pace_hz: float) -> None:
        """The command publishers, then the GUI in its order on the page: the status, the Timing
        panel, the controls (attack, clock, fault models, real time, hosts), the Follow and
        Frame controls, the plots and the scene."""
        scenario, gui, run_id = self.scenario, self.server.gui, self.run_id
        self._attack_pub = reliable_publisher(session, names.attack_control(run_id))
        self._clock_pub = reliable_publisher(session, names.clock_control(run_id))
        self._hosts_pub = reliable_publisher(session, names.hosts_control(run_id))
        self.status = gui.add_markdown("starting")
        with gui.add_folder("Timing"):
            self.timing_panel = gui.add_markdown(render_timing(self.timing.view()))
        self.controls = Controls(
            gui,
            scenario,
            attack=self._publish(self._attack_pub),
            clock=self._publish(self._clock_pub),
            pace_hz=pace_hz,
        )
        self.model_controls = ModelControls(
            gui, scenario, self.controls, self._publish(self._attack_pub)
        )
        self.realtime_controls = RealtimeControls(gui, scenario, self._publish(self._attack_pub))
        self.host_controls = host_controls(gui, scenario, self._publish(self._hosts_pub))
        self.follow = gui.add_checkbox("Follow formation", initial_value=True)
        self.frame = add_frame_control(gui, scenario)
        self.frame.on_update(lambda _e: self._redraw())
        self.plots = LivePlots(gui, scenario)
        self.scene = FormationScene(self.server.scene, scenario)

    def _subscribe(self, session: zenoh.Session) -> list[zenoh.Subscriber]:
        """The run's streams the dashboard draws: the agents' states, the proxy's steps, the
        applied commands, in real time the fates and agent steps, the launcher's events and the
        clock's ticks."""
        run_id = self.run_id
        return [
            session.declare_subscriber(  # one batch per agent process and step
                names.states(run_id, "*"), self._cb(StateBatch, self._on_states)
            ),
            session.declare_subscriber(
                names.proxy_step(run_id), self._cb(ProxyStep, self.store.on_proxy_step)
            ),
            session.declare_subscriber(names.applied(run_id, "**"), self._on_applied),
            session.declare_subscriber(  # real time: one fate per packet, one record per step
                names.packet_fate(run_id, "*"), self._cb(PacketFate, self._on_fate)
            ),
            session.declare_subscriber(
                names.agent_step(run_id, "*"), self._cb(AgentStep, self._on_agent_step)
            ),
            session.declare_subscriber(names.events(run_id), self._cb(Event, self._on_event)),
            session.declare_subscriber(names.clock_tick(run_id), self._cb(Tick, self._on_tick)),
        ]

    @staticmethod
    def _publish(pub: zenoh.Publisher) -> Callable[[Message], None]:
        def send(cmd: Message) -> None:
            pub.put(encode(cmd))

        return send

    @staticmethod
    def _cb(kind: type, handler: Callable) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            # A bad message must not kill the Zenoh callback thread.
            with contextlib.suppress(MessageError):
                handler(decode(sample.payload.to_bytes(), kind))

        return on_sample

    def _on_states(self, batch: StateBatch) -> None:
        for r in batch.states:
            self.store.on_state(r)

    def _on_event(self, msg: Event) -> None:
        """Process deaths, restarts and missing agents from the launcher (names.events)."""
        if msg.event in ("died", "restarted", "missing", "rejoined", "partitioned", "reconnected"):
            code = f" (exit {msg.code})" if msg.code is not None else ""
            step = "?" if msg.step is None else msg.step
            self.faults.append(f"- step {step}: {msg.role} {msg.event}{code}")
            self.store.bump()

    def _on_tick(self, msg: Tick) -> None:
        """The clock's pace, from its ticks: the truth, whatever the slider said before."""
        if msg.hz != self.pace_hz:
            self.pace_hz = msg.hz
            self.store.bump()

    def _on_fate(self, msg: PacketFate) -> None:
        self.timing.on_fate(msg)
        self.store.bump()

    def _on_agent_step(self, msg: AgentStep) -> None:
        self.timing.on_step(msg)
        self.store.bump()

    def _redraw(self) -> None:
        self.store.bump()

    def _on_applied(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError, ValueError, IndexError):
            _run, parts = names.parse(str(sample.key_expr))  # proxy, clock, agent/3, ...
            role = "/".join(parts[:-1])
            self.store.on_applied(role, decode(sample.payload.to_bytes(), Applied))

    # ----------------------------------------------------------------------------- drawing
    def _mirror(self, snap: Snapshot) -> None:
        """Reflect applied commands (from any source, e.g. `testudo attack`) in the controls."""
        new = snap.applied[self._applied_seen :] if self._applied_seen <= len(snap.applied) else ()
        self._applied_seen = len(snap.applied)
        c = self.controls
        for _role, msg in new:
            cmd = msg.command
            self.model_controls.mirror(msg)
            with c.quietly():
                if isinstance(cmd, SetMode) and cmd.agent in self.modes:
                    self.modes[cmd.agent] = cmd.mode
                    c.dos[cmd.agent].value = cmd.mode == "force"
                elif isinstance(cmd, StopAll):
                    for i in self.modes:
                        self.modes[i] = "auto"
                        c.dos[i].value = False
                elif isinstance(cmd, SetAttack):
                    if cmd.probability is not None:
                        c.probability.value = float(cmd.probability)
                    if cmd.max_burst is not None:
                        c.max_burst.value = int(cmd.max_burst)
                elif isinstance(cmd, Pause | Resume):
                    self.clock_state = "paused" if isinstance(cmd, Pause) else "running"
                elif isinstance(cmd, Pace):
                    self.pace_hz = float(cmd.hz)
                    c.show_pace(self.pace_hz)

    def draw(self, snap: Snapshot) -> None:
        """Draw one frame from `snap` (the render thread calls this)."""
        self._mirror(snap)
        if self.pace_hz is not None and not self._pace_shown:
            self._pace_shown = True
            self.controls.show_pace(self.pace_hz)  # the slider starts at the real pace
        with self.server.atomic():
            self.scene.draw(snap, str(self.frame.value))
            self.plots.draw(snap)
            timing = self.timing.view()
            if timing.mode == "realtime":
                self.realtime_controls.enable()
            self.timing_panel.content = render_timing(timing)
            self.status.content = render_status(
                self.scenario,
                self.run_id,
                snap,
                verdict=self.verdict,
                alpha=float(self.controls.probability.value),
                max_burst=int(self.controls.max_burst.value),
                modes=self.modes,
                clock=self.clock_state,
                pace_hz=self.pace_hz,
                precision_horizon=self.horizon,
            )
            self.status.content += "\n\n" + frame_note(self.scenario, self.frame.value, self.scene)
            if self.faults:
                faults = "\n".join(["", "", "**process faults** (newest last)", *self.faults])
                self.status.content += faults
        if self.follow.value:
            follow(self.server, self.scene.centre, self.scene.extent)

    def _take_snapshot(self) -> tuple[int, Snapshot]:
        snap = self.store.snapshot()
        return snap.version, snap

    def close(self) -> None:
        """Stop drawing, undeclare everything, stop the web server (frees its port)."""
        self._frames.stop()
        for s in self._subs:
            s.undeclare()
        self._token.undeclare()
        self._attack_pub.undeclare()
        self._clock_pub.undeclare()
        self._hosts_pub.undeclare()
        self.server.stop()
