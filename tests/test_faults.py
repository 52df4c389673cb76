"""Faults performed for real on a running `testudo run`: agents killed (kill -9) and
frozen (SIGSTOP), the proxy, clock and recorder killed, the launcher killed. Runs use the
default per-run credentials; the test watches with the run's `cli` credentials."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import ROOT, wait_for
from test_runtime import cli, leftovers, read_mcap, reference

from testudo.agents.dos import AttackModel
from testudo.agents.measures import consensus_error, offsets_of
from testudo.logformat import names
from testudo.model.scenario import load_scenario
from testudo.network import security
from testudo.network.proxy import LOST_AFTER
from testudo.network.role import open_client
from testudo.network.session import Endpoints, free_port

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"
pytestmark = pytest.mark.zenoh


def role_argv(p: psutil.Process) -> list[str]:
    """A child's arguments after `python -P -m testudo`: [ROLE, ...] ([] if none)."""
    full = p.cmdline()
    at = full.index("-m") + 1 if "-m" in full else len(full)
    return full[at + 1 :] if full[at : at + 1] == ["testudo"] else []


class LiveRun:
    """A `testudo run` subprocess and a watching session with the run's cli credentials."""

    def __init__(self, tmp: Path, rid: str, *extra: str, scenario: Path = WEDGE) -> None:
        self.rid, self.port, self.out = rid, free_port(), tmp / "run"
        argv = cli("run", str(scenario), "--out", str(self.out), "--run-id", rid, "--quiet",
                   "--port", str(self.port), *extra)  # fmt: skip
        if "--dashboard" in argv:
            argv.remove("--dashboard")
        else:
            argv.append("--no-dashboard")
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT)  # fmt: skip
        self.session = None
        self.q: dict[str, queue.Queue] = {}
        self.subs: list = []
        try:
            config: security.Fragment = ()
            if "--no-auth" not in extra:
                cred = self.out / "credentials" / "cli.cred"
                assert wait_for(cred.exists, 30), "the run's credentials"
                config = security.client_config_from_file(cred)
            ep = Endpoints(connect=(f"tcp/127.0.0.1:{self.port}",), config=config)
            self.session = open_client(ep, timeout=30)
        except BaseException:
            self.kill()
            raise

    def watch(self, key: str) -> queue.Queue:
        q = self.q[key] = queue.Queue()
        self.subs.append(
            self.session.declare_subscriber(key, lambda s: q.put(json.loads(s.payload.to_bytes())))
        )
        return q

    def until(self, key: str, pred, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            msg = self.q[key].get(timeout=max(0.01, deadline - time.monotonic()))
            if pred(msg):
                return msg

    def child(self, role: str) -> psutil.Process:
        """The launcher's child of `role`: "proxy", "clock", ... or "agent/2" (its --ids)."""
        for p in psutil.Process(self.proc.pid).children():
            cmd = role_argv(p)
            if role.startswith("agent/"):
                if cmd[:1] == ["agent"] and cmd[cmd.index("--ids") + 1] == role[6:]:
                    return p
            elif cmd[:1] == [role]:
                return p
        raise AssertionError(f"no child {role}")

    def finish(self, timeout: float = 120.0) -> str:
        self.close()
        out, _ = self.proc.communicate(timeout=timeout)
        return out.decode()

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.subs = []
        if self.session is not None:
            self.session.close()
            self.session = None

    def kill(self) -> None:
        self.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=60)


@pytest.fixture
def runs():
    started: list[LiveRun] = []
    yield started
    for r in started:  # a failed test must not leave its run going
        r.kill()


def salvage(path: Path) -> dict[tuple[str, ...], list[dict]]:
    """read_mcap for a file cut by kill -9: every message up to the break."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    msgs: dict[tuple[str, ...], list[dict]] = {}
    with open(path, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.topic in names.DERIVED_TOPICS:
                    continue  # the recorder's Foxglove channels
                _, parts = names.parse(channel.topic)
                msgs.setdefault(parts, []).append(json.loads(message.data))
        except (McapError, EOFError, ValueError):
            pass  # the break: keep what came before it
    return msgs


def events_of(msgs) -> list[dict]:
    return msgs.get(("events",), [])


def z_at(msgs, sc, k: int) -> np.ndarray:
    z = np.full((len(sc.agents), sc.dynamics.n), np.nan)
    for a in sc.agents:
        for m in msgs[("agent", str(a.id), "state")]:
            if m["step"] == k:
                z[a.id] = m["z"]
    return z


def test_agent_killed_is_predicted_then_lost_and_rejoins_with_restart(tmp_path, runs):
    T, rid = 700, "fkill"
    sc = load_scenario(WEDGE).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "100", "--restart")
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    r.until(step_key, lambda m: m["step"] >= 150, timeout=60)
    victim = r.child("agent/2")
    victim.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    first = r.until(step_key, lambda m: 2 in m.get("missing", ()))
    noticed = time.monotonic() - t_kill
    back = r.until(step_key, lambda m: m["step"] > first["step"] and 2 not in m.get("missing", ()))
    out = r.finish()
    assert r.proc.returncode == 0, out
    msgs = read_mcap(r.out / "run.mcap")
    steps = msgs[("proxy", "step")]
    assert [m["step"] for m in steps] == list(range(T)), "the run went on to the end"
    missing = [m["step"] for m in steps if 2 in m.get("missing", ())]
    assert missing == list(range(missing[0], missing[-1] + 1)), "one outage"
    assert noticed < 2.0, f"the death took {noticed:.2f} s to notice"
    # its receivers were told: missing at once, "lost" (left out of (9)) after LOST_AFTER
    receivers = [r_ for r_ in range(1, len(sc.agents)) if 2 in [j for j, _ in sc.in_neighbours(r_)]]
    assert receivers, "agent 2 has no out-neighbours: the test would be weak"
    inbox = {m["step"]: m for m in msgs[("agent", str(receivers[0]), "inbox")]}
    k0 = missing[0]
    assert 2 in inbox[k0]["missing"] and 2 not in inbox[k0].get("lost", [])
    assert 2 in inbox[k0 + 11]["lost"]
    ev = events_of(msgs)
    died = [e for e in ev if e["event"] == "died" and e["role"] == "agent/2"]
    assert len(died) == 1 and died[0]["code"] == -signal.SIGKILL
    assert abs(died[0]["step"] - k0) <= 20, (died, k0)
    assert [e["step"] for e in ev if e["event"] == "missing" and e.get("agent") == 2] == [k0]
    assert any(e["event"] == "restarted" and e["role"] == "agent/2" for e in ev)
    assert any(e["event"] == "rejoined" and e.get("agent") == 2 for e in ev)
    assert back["step"] == missing[-1] + 1
    # the restarted agent published states again, and the formation recovered
    rejoined = sorted(m["step"] for m in msgs[("agent", "2", "state")] if m["step"] > k0)
    assert rejoined and rejoined[-1] == T - 1
    err = consensus_error(z_at(msgs, sc, T - 1)[None], offsets_of(sc))[0]
    assert err < 0.1, f"consensus error {err:.3g} after the restart (floor ~0.02)"
    assert leftovers(rid) == []


def test_a_packed_process_killed_takes_its_agents_down_together_and_back_with_restart(
    tmp_path, runs
):
    T, rid = 700, "fpack"
    sc = load_scenario(WEDGE).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "100", "--restart",
                "--agents-per-process", "3")  # fmt: skip
    runs.append(r)  # processes 0..2, 3..5 and 6
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    r.until(step_key, lambda m: m["step"] >= 150, timeout=60)
    r.child("agent/3,4,5").send_signal(signal.SIGKILL)
    first = r.until(step_key, lambda m: bool(m.get("missing")))
    assert first["missing"] == [3, 4, 5], "the process's agents go down together"
    r.until(step_key, lambda m: m["step"] > first["step"] and not m.get("missing"))
    out = r.finish()
    assert r.proc.returncode == 0, out
    msgs = read_mcap(r.out / "run.mcap")
    steps = msgs[("proxy", "step")]
    assert [m["step"] for m in steps] == list(range(T)), "the run went on to the end"
    down = [m["step"] for m in steps if m.get("missing")]
    assert all(m["missing"] == [3, 4, 5] for m in steps if m.get("missing"))
    assert down == list(range(down[0], down[-1] + 1)), "one outage, all three"
    # agent 6 (another process) hears agent 5: it predicts it, then leaves it out of (9)
    inbox = {m["step"]: m for m in msgs[("agent", "6", "inbox")]}
    k0 = down[0]
    assert inbox[k0]["missing"] == [5] and 5 not in inbox[k0].get("lost", [])
    # lost from its (LOST_AFTER + 1)-th missing step on, however long the restart took
    for j in down:
        lost = 5 in inbox[j].get("lost", [])
        assert lost == (j - k0 + 1 > LOST_AFTER), (j, k0, inbox[j])
    ev = events_of(msgs)
    died = [e for e in ev if e["event"] == "died" and e["role"] == "agent/3..5"]
    assert len(died) == 1 and died[0]["code"] == -signal.SIGKILL
    assert [e["role"] for e in ev if e["event"] == "restarted"] == ["agent/3..5"]
    assert sorted(e["agent"] for e in ev if e["event"] == "rejoined") == [3, 4, 5]
    for i in (3, 4, 5):  # all of them came back with the process and ran to the end
        rejoined = sorted(m["step"] for m in msgs[("agent", str(i), "state")] if m["step"] > k0)
        assert rejoined and rejoined[-1] == T - 1, i
    err = consensus_error(z_at(msgs, sc, T - 1)[None], offsets_of(sc))[0]
    assert err < 0.1, f"consensus error {err:.3g} after the restart (floor ~0.02)"
    assert leftovers(rid) == []


def test_frozen_agent_does_not_stall_the_lockstep(tmp_path, runs):
    T, rid = 400, "fstop"
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "100", "--step-timeout", "1")
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    r.until(step_key, lambda m: m["step"] >= 50, timeout=60)
    frozen = r.child("agent/5")
    frozen.send_signal(signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        first = r.until(step_key, lambda m: 5 in m.get("missing", ()), timeout=10)
        waited = time.monotonic() - t0
        r.until(step_key, lambda m: m["step"] >= first["step"] + 100, timeout=10)
    finally:
        frozen.send_signal(signal.SIGKILL)  # and SIGCONT, so that the kill is delivered
        frozen.send_signal(signal.SIGCONT)
    out = r.finish()
    assert r.proc.returncode == 0, out
    assert 0.9 <= waited < 3.0, f"the bounded wait took {waited:.2f} s (--step-timeout 1)"
    msgs = read_mcap(r.out / "run.mcap")
    assert [m["step"] for m in msgs[("proxy", "step")]] == list(range(T))
    assert all(5 in m["missing"] for m in msgs[("proxy", "step")][first["step"] :])
    assert leftovers(rid) == []


def test_killed_proxy_clock_and_recorder_are_restarted_and_the_run_completes(tmp_path, runs):
    T, rid = 600, "fserv"
    sc = load_scenario(WEDGE).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "60")
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    k = r.until(step_key, lambda m: m["step"] >= 40, timeout=60)["step"]
    for role in ("proxy", "clock", "record"):
        r.child(role).send_signal(signal.SIGKILL)
        k = r.until(step_key, lambda m, k=k: m["step"] >= k + 60, timeout=30)["step"]
    out = r.finish()
    assert r.proc.returncode == 0, out
    segments = sorted(p.name for p in r.out.glob("*.mcap"))
    assert segments == ["run.001.mcap", "run.mcap"]
    from testudo.analysis.reader import read_run

    data = read_run(r.out)  # both segments, in order
    first = salvage(r.out / "run.mcap")  # its recorder was killed
    second = read_mcap(r.out / "run.001.mcap")
    ev = events_of(first) + events_of(second)
    for role in ("proxy", "clock", "recorder"):
        assert [e["code"] for e in ev if e["event"] == "died" and e["role"] == role] == [-9]
        assert any(e["event"] == "restarted" and e["role"] == role for e in ev), role
    # a restarted proxy replays the attack exactly (no live commands) and the agents resent
    # what the dead one had not delivered: every recorded state equals the simulator's
    model = AttackModel(sc)
    want = {k: list(model.decide(k).attacked) for k in range(T)}
    rows = first[("proxy", "step")] + second[("proxy", "step")]
    assert all(m["attacked"] == want[m["step"]] and "missing" not in m for m in rows)
    ref = reference(sc, tmp_path)
    for a in sc.agents:
        steps = set()
        for msgs in (first, second):
            for m in msgs.get(("agent", str(a.id), "state"), []):
                np.testing.assert_allclose(m["z"], ref["z"][m["step"], a.id], rtol=1e-9)
                steps.add(m["step"])
        # the one gap is the recorder's down time (its length depends on the machine's load)
        gap = sorted(set(range(T)) - steps)
        assert {0, T - 1} <= steps, (a.id, min(steps), max(steps))
        assert not gap or gap == list(range(gap[0], gap[-1] + 1)), (a.id, gap)
    assert data is not None
    assert leftovers(rid) == []


def test_kill_9_of_the_launcher_takes_every_child_down_dashboard_included(tmp_path, runs):
    rid = "fnine"
    r = LiveRun(tmp_path, rid, "--steps", "2000", "--pace", "20", "--dashboard")
    runs.append(r)
    alive = queue.Queue()
    sub = r.session.liveliness().declare_subscriber(
        names.alive(rid, "dashboard"), lambda s: alive.put(s.kind), history=True
    )
    r.watch(names.proxy_step(rid))
    r.until(names.proxy_step(rid), lambda m: m["step"] >= 2, timeout=60)
    alive.get(timeout=60)  # the dashboard serves
    sub.undeclare()
    tree = psutil.Process(r.proc.pid).children(recursive=True)
    roles = sorted(role_argv(p)[0] for p in tree)
    assert roles == ["agent"] * 7 + ["clock", "dashboard", "proxy", "record", "router"], roles
    r.close()
    r.proc.send_signal(signal.SIGKILL)
    r.proc.wait(timeout=10)
    t0 = time.monotonic()
    _, alive_procs = psutil.wait_procs(tree, timeout=20)
    assert alive_procs == [] and leftovers(rid) == []
    assert time.monotonic() - t0 < 10
    msgs = read_mcap(r.out / "run.mcap")  # the orphaned recorder finalised what it had
    assert len(msgs[("proxy", "step")]) >= 3


@pytest.mark.parametrize(
    "extra",
    [(), ("--proxy-in-hub",), ("--agents-per-process", "3")],
    ids=["proxy-process", "proxy-in-hub", "packed"],
)
def test_kill_9_of_the_hub_is_survived_and_the_run_equals_the_simulator(tmp_path, runs, extra):
    T, rid = 600, f"fhub{len(extra)}"
    sc = load_scenario(WEDGE).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "60", *extra)
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    k = r.until(step_key, lambda m: m["step"] >= 120, timeout=60)["step"]
    hub = r.child("router")
    argv = role_argv(hub)
    hub.send_signal(signal.SIGKILL)
    again = wait_for(lambda: _other_router(r, hub.pid), 30)
    assert again, "the hub started again"
    assert _without_start_step(role_argv(again)) == _without_start_step(argv), "same endpoint"
    # the watching session (a client, like every role) reconnected: the run goes on
    r.until(step_key, lambda m: m["step"] >= k + 120, timeout=60)
    out = r.finish()
    assert r.proc.returncode == 0, out
    assert sorted(p.name for p in r.out.glob("*.mcap")) == ["run.mcap"]
    msgs = read_mcap(r.out / "run.mcap")
    ev = events_of(msgs)
    assert [e["code"] for e in ev if e["event"] == "died" and e["role"] == "router"] == [-9]
    seen = [e["event"] for e in ev if e["role"] == "router"]
    assert seen == ["started", "exited", "died", "restarted"]
    # every step once (the copies put again after the outage are not on the record twice),
    # none with a missing sender, the attack as drawn by the simulator's model
    model = AttackModel(sc)
    rows = sorted(msgs[("proxy", "step")], key=lambda m: m["step"])
    assert [m["step"] for m in rows] == list(range(T))
    assert all(m["attacked"] == list(model.decide(m["step"]).attacked) for m in rows)
    assert all("missing" not in m for m in rows), [m["step"] for m in rows if "missing" in m]
    (summary,) = msgs[("proxy", "summary")]
    assert summary.get("rejected", {}) == {}, "a copy was taken for a rejection"
    ref = reference(sc, tmp_path)
    for a in sc.agents:
        got = msgs[("agent", str(a.id), "state")]
        got = sorted(got, key=lambda m: m["step"])  # a copy of a lost one comes later
        assert [m["step"] for m in got] == list(range(T)), f"agent {a.id}: a state lost or twice"
        np.testing.assert_array_equal(np.array([m["z"] for m in got]), ref["z"][:, a.id])
    assert leftovers(rid) == []


def _other_router(r: LiveRun, dead: int) -> psutil.Process | None:
    try:
        p = r.child("router")
    except (AssertionError, psutil.Error):
        return None  # between the death and the restart (the dead one a zombie a moment)
    return p if p.pid != dead else None


def _without_start_step(argv: list[str]) -> list[str]:
    if "--start-step" not in argv:
        return argv
    i = argv.index("--start-step")
    return argv[:i] + argv[i + 2 :]
