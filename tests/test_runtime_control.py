"""Live control of a running `testudo run` (attack CLI, clock commands), the clock's logic, and
the parent watch (kill -9 of the launcher leaves nothing behind)."""

from __future__ import annotations

import json
import queue
import signal
import subprocess

import psutil
import pytest
from conftest import ROOT
from test_runtime import EX1, cli, finish, launch, leftovers, read_mcap

from testudo.logformat import names
from testudo.model.errors import CommandError, MessageError
from testudo.model.messages import ClockCommand, Pace, Pause, Resume, StepOnce, decode
from testudo.network.clock import LEAD, ClockState
from testudo.network.role import open_client
from testudo.network.session import Endpoints, free_port, reliable_publisher


def test_clock_unpaced_runs_lead_steps_ahead_and_pauses():
    c = ClockState(100)
    assert c.update(0.0) == LEAD - 1  # done = -1
    c.progress(10)
    assert c.update(0.0) == 10 + LEAD
    assert c.command(Pause()) == Pause()
    c.progress(30)
    assert c.update(1.0) == 10 + LEAD  # frozen while paused
    c.command(StepOnce())
    assert c.update(1.0) == 11 + LEAD
    c.command(Resume())
    assert c.update(1.0) == 30 + LEAD
    c.progress(99)
    assert c.update(2.0) == 99 and c.finished  # never beyond the last step


def test_clock_paced_is_one_step_per_period_and_one_ahead_at_most():
    c = ClockState(100, hz=10.0)
    assert c.update(0.0) == 0
    assert c.update(0.05) == 0  # the period is 0.1 s
    assert c.update(0.11) == 0  # and the proxy has not reported step 0
    c.progress(0)
    assert c.update(0.11) == 1
    c.progress(1)
    assert c.update(0.15) == 1 and c.update(0.22) == 2
    assert c.command(decode(b'{"op":"pace","hz":0}', ClockCommand)) == Pace(0.0)
    assert c.update(0.23) == 1 + LEAD


@pytest.mark.parametrize(
    ("cmd", "error", "match"),
    [
        (b'{"op":"pace","hz":-1}', CommandError, "hz: -1.0 is not a number >= 0"),
        (b'{"op":"pace","hz":true}', MessageError, r"got `bool` - at `\$.hz`"),
        (b'{"op":"jump"}', MessageError, r"Invalid value 'jump' - at `\$.op`"),
        (b'{"op":"step"}', CommandError, "only while paused"),
    ],
)
def test_clock_rejects_bad_commands(cmd, error, match):
    with pytest.raises(error, match=match):
        ClockState(10).command(decode(cmd, ClockCommand))


class Watch:
    """A test-side Zenoh client of a run, queueing the messages of a few keys."""

    def __init__(self, port: int, run_id: str, keys: list[str]) -> None:
        self.session = open_client(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)), timeout=60)
        self.q: dict[str, queue.Queue] = {k: queue.Queue() for k in keys}
        self.last: dict[str, dict] = {}  # the last message taken per key
        self.subs = [
            self.session.declare_subscriber(
                k, lambda s, k=k: self.q[k].put(json.loads(s.payload.to_bytes()))
            )
            for k in keys
        ]

    def until(self, key: str, pred, timeout: float = 30.0) -> dict:
        while True:
            msg = self.q[key].get(timeout=timeout)  # raises queue.Empty on the deadline
            self.last[key] = msg
            if pred(msg):
                return msg

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.mark.zenoh
def test_attack_cli_and_clock_commands_act_on_a_live_run(tmp_path):
    port, rid = free_port(), "live"
    proc = launch(
        EX1, tmp_path / "run", rid, "--steps", "150", "--pace", "25", "--port", str(port),
        "--agents-per-process", "7",
    )  # fmt: skip
    step_key, p_app, c_app = (
        names.proxy_step(rid),
        names.applied(rid, "proxy"),
        names.applied(rid, "clock"),
    )
    w = Watch(port, rid, [step_key, p_app, c_app])
    try:
        w.until(step_key, lambda m: m["step"] >= 3)
        hub = f"tcp/127.0.0.1:{port}"
        sent = subprocess.run(
            cli("attack", "--connect", hub, "--run-id", rid, "--force", "2"),
            cwd=ROOT, capture_output=True, timeout=60,
        )  # fmt: skip
        assert sent.returncode == 0, sent.stderr.decode()
        applied = w.until(p_app, lambda m: True)
        assert applied["command"] == {"op": "agent", "agent": 2, "mode": "force"}
        k0 = applied["step"]
        rows = [w.until(step_key, lambda m: m["step"] >= k0) for _ in range(5)]
        assert all(2 in m["attacked"] for m in rows), rows  # forced beyond the burst bound d=2
        pub = reliable_publisher(w.session, names.clock_control(rid))
        pub.put(b'{"op":"warp"}')
        assert "error" in w.until(c_app, lambda m: True)
        pub.put(b'{"op":"pause"}')
        k_pause = w.until(c_app, lambda m: True)["step"]
        if w.last[step_key]["step"] < k_pause:
            w.until(step_key, lambda m: m["step"] == k_pause)
        assert w.last[step_key]["step"] == k_pause
        with pytest.raises(queue.Empty):
            w.until(step_key, lambda m: True, timeout=1.0)  # paused: nothing beyond k_pause
        pub.put(b'{"op":"step"}')
        assert w.until(c_app, lambda m: True)["step"] == k_pause + 1
        assert w.until(step_key, lambda m: True)["step"] == k_pause + 1
        pub.put(b'{"op":"pace","hz":0}')
        pub.put(b'{"op":"resume"}')
        w.until(step_key, lambda m: m["step"] == 149)
    except BaseException:
        proc.terminate()  # a failed test must not leave its run going
        raise
    finally:
        w.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert [m["command"] for m in msgs[("proxy", "applied")]] == [
        {"op": "agent", "agent": 2, "mode": "force"}
    ]
    attacked = {m["step"]: m["attacked"] for m in msgs[("proxy", "step")]}
    assert all(2 in attacked[k] for k in range(k0, 150))


@pytest.mark.zenoh
def test_kill_9_of_the_launcher_leaves_no_process(tmp_path):
    port, rid = free_port(), "killnine"
    proc = launch(
        EX1, tmp_path / "run", rid, "--steps", "200", "--pace", "20", "--port", str(port),
        "--agents-per-process", "7",
    )  # fmt: skip
    w = Watch(port, rid, [names.proxy_step(rid)])
    try:
        w.until(names.proxy_step(rid), lambda m: m["step"] >= 2)
    finally:
        w.close()
    tree = psutil.Process(proc.pid).children(recursive=True)
    assert len(tree) == 5
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    _, alive = psutil.wait_procs(tree, timeout=20)
    assert alive == [] and leftovers(rid) == []
    read_mcap(tmp_path / "run" / "run.mcap")  # the orphaned recorder still finalised it


@pytest.mark.zenoh
def test_attack_cli_refuses_a_run_without_a_proxy():
    """A command nobody would apply is an error, not a silent no-op."""
    from testudo.network.session import open_session

    port = free_port()
    hub = open_session(Endpoints(listen=(f"tcp/127.0.0.1:{port}",), mode="router"))
    try:
        done = subprocess.run(
            cli("attack", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "noproxy",
                "--force", "2", "--wait", "1"),
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        hub.close()
    assert done.returncode == 2
    err = done.stderr.strip()
    assert err.startswith("testudo: error: attack: no proxy of run noproxy is up"), err
    assert "\n" not in err
