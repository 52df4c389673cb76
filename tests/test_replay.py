"""`testudo replay` without a browser: the replay app on recorded runs, read through handles."""

from __future__ import annotations

import os
import pty
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from conftest import ROOT, plane_text, wait_for

from testudo.analysis.reader import read_run
from testudo.dashboard.replay import ReplayApp, planar_track, recorded_pace
from testudo.dashboard.scene import camera_sees
from testudo.frontend.cli import main
from testudo.frontend.commands.replay import group_runs
from testudo.logformat import names
from testudo.logformat.mcap_log import McapLog
from testudo.model.messages import Applied, SetMode, Tick, encode
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.session import free_port
from testudo.network.simulated import record_run

PLANE = plane_text(steps=120, window=(50, 70))


def plane(comp: str = "predict"):
    return parse_scenario(PLANE.replace("COMP", comp), f"plane-{comp}")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A simulated run, plus a recorder segment with clock ticks (20 steps/s) and a command."""
    sc = plane()
    folder = tmp_path_factory.mktemp("run")
    record_run(sc, folder / "run.mcap", run_id="rp")
    info = {"run_id": "rp", "source": "run", "steps": sc.run.steps}
    with McapLog(folder / "run.001.mcap", scenario_text=sc.text, run_info=info) as log:
        for k in range(0, sc.run.steps, 10):
            log.write(names.clock_tick("rp"), encode(Tick(k, 20.0)), 1_000 + k)
        force = Applied(40, SetMode(2, "force"))
        log.write(names.applied("rp", "proxy"), encode(force), 2_000)
    return sc, folder


def seek(app: ReplayApp, k: int) -> None:
    app.step.value = k
    assert app.wait_drawn(app.version, 10.0)


def test_the_step_slider_draws_the_record(recorded):
    sc, folder = recorded
    run = read_run(folder)
    assert recorded_pace(run) == (20.0, "the clock's pace, 20 steps/s")
    with ReplayApp([run], port=0) as app:
        assert app.step.label == "Step" and app.step.max == sc.run.steps - 1
        assert app.speed.value == 20.0  # the recorded pace
        assert app.frame.value == "World"  # rho(A) = 1
        for k in (0, 57, 119):
            seek(app, k)
            for i in sc.agent_ids:
                got = np.asarray(app.tracks[0].scene.markers[i].position)[:2]
                np.testing.assert_allclose(got, run.x[k, i, [0, 1]])
            status = app.status.content
            assert f"**step** {k} / {sc.run.steps}" in status
            assert f"{int(run.sent[k])} sent, {int(run.dropped[k])} dropped" in status
            for a in (1, 2, 3):
                now = "attacked" if run.attacked[k, a] else "delivered"
                assert f"| {a} | " in status and f"| {now} |" in status.split(f"| {a} | ")[1]
        seek(app, 57)  # inside the window of agent 3: attacked, its in-links dropped
        assert "| 3 | auto | attacked |" in app.status.content
        assert "dropped 1→3, 2→3" in app.status.content
        seek(app, 40)
        assert "**commands at step 40**: step 40: DoS forced on agent 2" in app.status.content
        assert "| 2 | force |" in app.status.content
        seek(app, 39)
        assert "| 2 | auto |" in app.status.content  # not yet applied at step 39


def test_play_runs_to_the_end_and_pause_holds(recorded):
    sc, folder = recorded
    with ReplayApp([read_run(folder)], port=0) as app:
        app.speed.value = 1000.0
        assert (app.play_button.label, app.pause_button.label) == ("Play", "Pause")
        app.play()
        assert wait_for(lambda: not app.playing), app.step.value
        assert app.step.value == sc.run.steps - 1
        seek(app, 10)
        app.speed.value = 1.0
        app.play()
        app.pause()
        k = app.step.value
        assert app.wait_drawn(app.version, 5.0) and app.step.value == k
        assert "replay, paused" in app.status.content


def test_several_runs_overlay_one_colour_each(tmp_path):
    paths = []
    for comp in ("predict", "hold", "none"):
        p = tmp_path / f"{comp}.mcap"
        record_run(plane(comp), p, run_id=comp)
        paths.append(p)
    runs = [read_run(p) for p in paths]
    np.testing.assert_array_equal(runs[0].attacked, runs[1].attacked)  # one attack sequence
    with ReplayApp(runs, port=0) as app:
        seek(app, 80)
        colours = {tuple(np.asarray(t.scene.markers[1].color)) for t in app.tracks}
        assert len(colours) == 3
        for t, run in zip(app.tracks, runs, strict=True):
            for i in run.scenario.agent_ids:
                got = np.asarray(t.scene.markers[i].position)[:2]
                np.testing.assert_allclose(got, t.scene.to_scene(run.x[80, i, [0, 1]]))
        for comp in ("predict", "hold", "none"):
            assert f"| {comp} {comp} |" in app.status.content


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "scenarios").glob("paper*.toml")))
def test_paper_scenarios_in_view_at_step_500_in_replay(tmp_path, name):
    sc = load_scenario(name).with_overrides(steps=501)
    record_run(sc, tmp_path / "run.mcap")
    with ReplayApp([read_run(tmp_path / "run.mcap")], port=0) as app:
        assert app.frame.value == "Leader"
        seek(app, 500)
        scene = app.tracks[0].scene
        pos = np.array([m.position for m in scene.markers.values()])
        assert np.isfinite(pos).all() and np.abs(pos).max() < 1e6
        cam = app.server.initial_camera
        seen = camera_sees(
            pos, position=cam.position, look_at=cam.look_at, fov=cam.fov,
            aspect=1400 / 1100, near=cam.near, far=cam.far,
        )  # fmt: skip
        assert seen.all()
        assert "the leader's state grows without bound" in app.status.content
        assert "**step** 500 / 501 · **t** 50.00 s" in app.status.content  # the run's --steps


def test_planar_track_integrates_speed_and_heading_as_the_store():
    sc = load_scenario("paper-example-1").with_overrides(steps=5)

    class Run:
        scenario = sc
        x = np.random.default_rng(3).normal(size=(5, 7, 2))

    p = planar_track(Run)
    v, th = Run.x[:, :, 0], Run.x[:, :, 1]
    want = np.zeros((5, 7, 2))
    want[:, :, 1] = -np.arange(7)
    for k in range(1, 5):
        want[k] = want[k - 1] + 0.1 * np.stack([v[k - 1] * np.cos(th[k - 1]),
                                                v[k - 1] * np.sin(th[k - 1])], axis=-1)  # fmt: skip
    np.testing.assert_allclose(p, want, rtol=1e-12, atol=1e-12)


def test_runs_and_segments_are_grouped(tmp_path):
    (tmp_path / "d").mkdir()
    got = group_runs(
        (tmp_path / "a.mcap", tmp_path / "a.001.mcap", tmp_path / "b.mcap", tmp_path / "d")
    )
    assert got == [
        [tmp_path / "a.mcap", tmp_path / "a.001.mcap"],
        [tmp_path / "b.mcap"],
        [tmp_path / "d"],
    ]


def test_bad_input_is_one_line(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nothing.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing.mcap: no such file" in err
    assert main(["replay", str(tmp_path), "--speed", "-1"]) == 2
    assert "--speed: must be positive" in capsys.readouterr().err


def test_after_run_ends_by_itself_without_a_terminal(recorded, capsys, monkeypatch):
    _sc, folder = recorded
    monkeypatch.delenv("CI", raising=False)
    t0 = time.monotonic()
    assert main(["replay", str(folder), "--after-run"]) == 0  # pytest's stdin: no terminal
    monkeypatch.setenv("CI", "true")
    assert main(["replay", str(folder), "--after-run"]) == 0
    assert time.monotonic() - t0 < 5.0  # nothing was served in between
    out = capsys.readouterr().out.splitlines()
    assert out == [f"replay: skipped (CI or no terminal); later: testudo replay {folder}"] * 2


@pytest.mark.process
def test_after_run_takes_over_the_dashboards_port_until_ctrl_c(recorded, tmp_path):
    _sc, folder = recorded
    run = tmp_path / "run"
    run.mkdir()
    for f in folder.glob("*.mcap"):
        (run / f.name).write_bytes(f.read_bytes())
    port = free_port()
    (run / "logs").mkdir()
    (run / "logs" / "dashboard.log").write_text(f"noise\ndashboard: http://127.0.0.1:{port}\n")
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    primary, secondary = pty.openpty()  # a terminal on stdin: someone could press Ctrl-C
    proc = subprocess.Popen(
        [sys.executable, "-P", "-m", "testudo", "replay", str(run), "--after-run"],
        stdin=secondary, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line == f"replay: http://127.0.0.1:{port}\n"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=10) as r:
            assert r.status == 200
        assert proc.poll() is None  # still serving
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(primary)
        os.close(secondary)
