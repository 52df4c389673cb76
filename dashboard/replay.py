"""The dashboard on a recorded run: the same scene, plots and status, driven by a `Step` slider.

A replay reads whole runs (testudo.analysis.reader) and draws step K of each as the live
dashboard drew it: the formation (in the World or Leader frame), the attack state, the
messages' fates and the commands applied up to K. `Play` advances K at the speed control's
steps per second, which starts at the run's recorded pace: the pace its clock's ticks carry
(`testudo run --pace`), else the rate its proxy's records arrived at (unpaced), else 1/dt (a
`testudo simulate --record` file has no clock). Several runs are overlaid, one colour each, so
predict, hold and none can be compared on one attack sequence. The Timing panel counts the
first run's fates and agent steps up to K (dashboard/timing.py), as the live one did.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time

import numpy as np
import viser

from testudo.analysis.reader import RunData
from testudo.analysis.timing import fates_of, is_realtime, step_lines
from testudo.dashboard.app import add_frame_control, frame_note
from testudo.dashboard.frames import FramedApp, FrameLoop
from testudo.dashboard.plots import LivePlots
from testudo.dashboard.scene import FormationScene, follow, scene_transform
from testudo.dashboard.sentences import command_sentence
from testudo.dashboard.status import render_status, theorem1_verdict
from testudo.dashboard.store import Snapshot
from testudo.dashboard.timing import TimingTally, render_timing
from testudo.model.controller import describe
from testudo.model.messages import Applied, SetAttack, SetMode, StopAll, Tick

# One colour per overlaid run (the first as the live dashboard when it is alone).
RUN_COLOURS = ((40, 110, 220), (230, 120, 20), (40, 170, 70), (150, 60, 200), (200, 40, 120))
SPEED_LIMIT = 1000.0


def planar_track(run: RunData) -> np.ndarray:
    """World points [step, agent, 2] as the live store makes them (testudo.dashboard.store)."""
    sc, x = run.scenario, run.x
    view = sc.view
    kind = view.kind if view is not None else "position"
    i, j = view.components if view is not None else (0, min(1, x.shape[2] - 1))
    if kind == "position":
        return x[:, :, [i, j]].copy()
    # p(k) = p(k-1) + dt v(k-1) (cos theta(k-1), sin theta(k-1)), from (0, -agent)
    with np.errstate(over="ignore", invalid="ignore"):
        v, th = x[:, :, i], x[:, :, j]
        step = sc.run.dt * np.stack([v * np.cos(th), v * np.sin(th)], axis=-1)
        p = np.zeros_like(step)
        p[1:] = np.cumsum(step[:-1], axis=0)
    p[:, :, 1] -= np.arange(x.shape[1])
    return p


def recorded_pace(run: RunData) -> tuple[float, str]:
    """(steps per second, where the figure comes from) of the run as it was recorded."""
    ticks = [t for t in run.other.get("clock/tick", []) if isinstance(t, Tick)]
    if ticks and ticks[-1].hz > 0:
        return float(ticks[-1].hz), f"the clock's pace, {ticks[-1].hz:g} steps/s"
    log = run.step_log_ns
    if ticks and run.steps > 1 and log[-1] > log[0]:
        rate = (run.steps - 1) / ((log[-1] - log[0]) / 1e9)
        return float(rate), f"as fast as lockstep, measured {rate:.0f} steps/s"
    return 1.0 / run.scenario.run.dt, f"no clock recorded: 1/dt = {1 / run.scenario.run.dt:g}"


def applied_records(run: RunData) -> list[tuple[str, Applied]]:
    """(role, record) of every command a role applied (the proxy, the clock, an agent's
    process: a stall), by step."""
    out = [
        (key.removesuffix("/applied"), msg)
        for key, msgs in run.other.items()
        if key.endswith("/applied")
        for msg in msgs
        if isinstance(msg, Applied)
    ]
    return sorted(out, key=lambda r: r[1].step)


def timing_tally(run: RunData) -> tuple[TimingTally, float | None]:
    """The timing panel's counts of a record's fate and timing channels, and the period the
    run was set to (its metadata; None for a lockstep record)."""
    sc = _as_run(run)
    if is_realtime(run) and not sc.run.realtime:  # a lockstep file run with --realtime
        sc = sc.as_realtime()
    tally = TimingTally(sc, history=max(1, run.steps))
    fates, steps = fates_of(run)  # columns: each row made a message as it is counted
    for f in fates:
        tally.on_fate(f)
    for a in steps:
        tally.on_step(a)
    period = run.run_info["timing"].get("period_ms") if is_realtime(run) else None
    return tally, period if isinstance(period, int | float) else None


@dataclasses.dataclass
class _Track:
    """One run prepared for drawing: its full snapshot and scene."""

    run: RunData
    base: Snapshot
    applied: list[tuple[str, Applied]]
    scene: FormationScene
    colour: tuple[int, int, int] | None


class ReplayApp(FramedApp):
    """A viser server replaying `runs` (the first drives the plots and the status table)."""

    def __init__(
        self,
        runs: list[RunData],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        fps: float = 20.0,
        speed: float | None = None,
    ) -> None:
        if not runs:
            raise ValueError("no run to replay")
        self.runs, self.fps = runs, fps
        self.T = min(r.steps for r in runs)
        first = runs[0].scenario
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner; stdout has our URL
            self.server = viser.ViserServer(host=host, port=port, label="testudo replay")
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        self.pace, self.pace_source = recorded_pace(runs[0])
        self.timing_lines = step_lines(runs[0])
        self.status = gui.add_markdown("loading")
        self.timing, self.timing_period = timing_tally(runs[0])
        with gui.add_folder("Timing"):
            self.timing_panel = gui.add_markdown("loading")
        with gui.add_folder("Replay"):
            self.step = gui.add_slider("Step", min=0, max=self.T - 1, step=1, initial_value=0)
            self.play_button = gui.add_button("Play")
            self.pause_button = gui.add_button("Pause")
            self.speed = gui.add_slider(
                "Speed (steps/s)",
                min=1.0,
                max=SPEED_LIMIT,
                step=1.0,
                initial_value=min(SPEED_LIMIT, max(1.0, round(speed or self.pace))),
            )
        self.follow = gui.add_checkbox("Follow formation", initial_value=True)
        self.frame = add_frame_control(gui, first)
        self.plots = LivePlots(gui, first)
        self.verdict = theorem1_verdict(first)
        self.tracks = []
        for r, run in enumerate(runs):
            colour = None if len(runs) == 1 else RUN_COLOURS[r % len(RUN_COLOURS)]
            scene = FormationScene(
                self.server.scene,
                run.scenario,
                prefix=() if len(runs) == 1 else ("run", r),
                colour=colour,
                label="" if len(runs) == 1 else f" ({_label(run)})",
                grid=r == 0,
            )
            self.tracks.append(
                _Track(run, _base_snapshot(run), applied_records(run), scene, colour)
            )
        self.playing = False
        self._play_from = (0, 0.0)  # (step, monotonic time) when Play was pressed
        self._setting = False  # the player moves the slider: not a user's seek
        self.version = 1
        self._frames: FrameLoop[None] = FrameLoop(
            "replay",
            fps,
            current=lambda: self.version,
            take=lambda: (self.version, None),
            draw=lambda _none: self.draw(),
            before=self._play_on,
            drawn=0,
        )
        self.step.on_update(lambda _e: self._on_seek())
        self.speed.on_update(lambda _e: self._restart_clock())
        self.frame.on_update(lambda _e: self._bump())
        self.follow.on_update(lambda _e: self._bump())
        self.play_button.on_click(lambda _e: self.play())
        self.pause_button.on_click(lambda _e: self.pause())
        self._frames.start()

    # ------------------------------------------------------------------------ playback
    def _bump(self) -> None:
        self.version += 1

    def _on_seek(self) -> None:
        if not self._setting:
            self._restart_clock()
        self._bump()

    def _restart_clock(self) -> None:
        self._play_from = (int(self.step.value), time.monotonic())

    def play(self) -> None:
        """Play from the shown step (from the start when at the end), at the chosen speed."""
        if int(self.step.value) >= self.T - 1:
            self._set_step(0)  # at the end, Play starts again from the start
        self._restart_clock()
        self.playing = True
        self._bump()

    def pause(self) -> None:
        """Hold the shown step."""
        self.playing = False
        self._bump()

    def _set_step(self, k: int) -> None:
        self._setting = True
        try:
            self.step.value = k
        finally:
            self._setting = False

    def _advance(self) -> None:
        k0, t0 = self._play_from
        k = min(self.T - 1, k0 + int(float(self.speed.value) * (time.monotonic() - t0)))
        if k != int(self.step.value):
            self._set_step(k)
        if k >= self.T - 1:
            self.playing = False
            self._bump()

    # ------------------------------------------------------------------------ drawing
    def draw(self) -> None:
        """Draw step K = the slider's value of every run."""
        k = int(self.step.value)
        frame = str(self.frame.value)
        snaps = [_at(t, k) for t in self.tracks]
        boxes = [t.scene.bounds(s, frame, k) for t, s in zip(self.tracks, snaps, strict=True)]
        boxes = [b for b in boxes if b is not None]
        transform = None
        if boxes:
            lo = np.min([b[3] for b in boxes], axis=0)
            hi = np.max([b[4] for b in boxes], axis=0)
            transform = scene_transform(lo, hi)  # one scale for every overlaid run
        with self.server.atomic():
            for t, snap in zip(self.tracks, snaps, strict=True):
                t.scene.draw(snap, frame, upto=k, transform=transform)
            self.plots.draw(snaps[0], upto=k)
            self.status.content = self.render(k, snaps)
            self.timing_panel.content = self.render_timing(k)
        if self.follow.value and boxes:
            scenes = [t.scene for t in self.tracks]
            lo = np.min([s.centre - s.extent / 2 for s in scenes], axis=0)
            hi = np.max([s.centre + s.extent / 2 for s in scenes], axis=0)
            follow(self.server, (lo + hi) / 2, float(np.max(hi - lo)))

    def render(self, k: int, snaps: list[Snapshot]) -> str:
        """The status markdown of step K (the live panel's, plus the replay's own lines)."""
        t0 = self.tracks[0]
        sc = _as_run(t0.run)
        alpha, burst, modes = _attack_state(sc, t0.applied, k)
        text = render_status(
            sc,
            t0.run.run_id,
            snaps[0],
            verdict=self.verdict,
            alpha=alpha,
            max_burst=burst,
            modes=modes,
            clock="replay, playing" if self.playing else "replay, paused",
            pace_hz=self.pace,
        )
        run = t0.run
        fates = run.fate[k]
        dropped = [
            f"{e.sender}→{e.receiver}" for e, f in zip(sc.edges, fates, strict=True) if f == 0
        ]
        lines = [
            "",
            f"**replay** step {k} / {self.T} · speed {float(self.speed.value):g} steps/s"
            f" (recorded: {self.pace_source})",
            f"**messages at step {k}**: {int(run.sent[k])} sent, {int(run.dropped[k])} dropped,"
            f" {int(run.delivered[k])} delivered"
            + (f" · dropped {', '.join(dropped)}" if dropped else ""),
        ]
        if self.timing_lines[k]:  # a real-time record: late packets, missed steps
            lines.append(self.timing_lines[k])
        now = [msg for _role, msg in t0.applied if msg.step == k]
        if now:
            lines.append(f"**commands at step {k}**: " + "; ".join(map(command_sentence, now)))
        if len(self.tracks) > 1:
            lines += [
                "",
                "| run | colour | controller | compensation | mean formation error at K |",
            ]
            lines.append("|---|---|---|---|---|")
            for t in self.tracks:
                err = _mean_error(t.run, k)
                rgb = "#%02x%02x%02x" % (t.colour or (0, 0, 0))
                lines.append(
                    f"| {_label(t.run)} | {rgb} | {describe(t.run.scenario.controller)} | "
                    f"{t.run.scenario.compensation} | {err:.3g} |"
                )
        lines.append("")
        lines.append(frame_note(sc, str(self.frame.value), t0.scene))
        return text + "\n".join(lines)

    def render_timing(self, k: int) -> str:
        """The timing panel of the first run at step K, as the live dashboard had it."""
        return render_timing(self.timing.view(k, period_ms=self.timing_period))

    def _play_on(self) -> None:
        if self.playing:
            self._advance()

    def close(self) -> None:
        """Stop drawing and the web server (frees its port)."""
        self._frames.stop()
        self.server.stop()


def _as_run(run: RunData):
    """The scenario as the run ran it: its recorded step count (`--steps`), not the file's."""
    steps = run.run_info.get("steps")
    return run.scenario.with_overrides(steps=steps if isinstance(steps, int) else run.steps)


def _label(run: RunData) -> str:
    return f"{run.run_id} {run.scenario.compensation}"


def _mean_error(run: RunData, k: int) -> float:
    offsets = np.array([a.offset for a in run.scenario.agents])
    with np.errstate(over="ignore", invalid="ignore"):
        e = run.z[k, 1:] - run.z[k, :1] - offsets[1:]
        return float((e**2).sum(axis=1).mean())


def _base_snapshot(run: RunData) -> Snapshot:
    T = run.steps
    return Snapshot(
        version=0,
        steps=np.arange(T),
        x=run.x,
        z=run.z,
        planar=planar_track(run),
        attacked=run.attacked,
        has_proxy=np.ones(T, dtype=bool),
        latest_step=T - 1,
        dropped_edges=(),
        proxy_step=T - 1,
        applied=(),
        step_rate=0.0,
    )


def _at(track: _Track, k: int) -> Snapshot:
    """The snapshot as the live dashboard had it at step K."""
    run, sc = track.run, track.run.scenario
    k = min(k, run.steps - 1)
    dropped = tuple(
        (e.sender, e.receiver) for e, f in zip(sc.edges, run.fate[k], strict=True) if f == 0
    )
    return dataclasses.replace(
        track.base,
        has_proxy=np.arange(run.steps) <= k,
        latest_step=k,
        proxy_step=k,
        dropped_edges=dropped,
        applied=tuple(r for r in track.applied if r[1].step <= k),
    )


def _attack_state(sc, applied: list[tuple[str, Applied]], k: int):
    """(alpha, d, modes) after the commands applied up to step K."""
    alpha, burst = sc.attack.probability, sc.attack.max_burst
    modes = {a.id: "auto" for a in sc.agents[1:]}
    for _role, msg in applied:
        if msg.step > k:
            break
        cmd = msg.command
        if isinstance(cmd, SetMode) and cmd.agent in modes:
            modes[cmd.agent] = cmd.mode
        elif isinstance(cmd, StopAll):
            modes = dict.fromkeys(modes, "auto")
        elif isinstance(cmd, SetAttack):
            alpha = alpha if cmd.probability is None else float(cmd.probability)
            burst = burst if cmd.max_burst is None else int(cmd.max_burst)
    return alpha, burst, modes
