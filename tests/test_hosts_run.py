"""`testudo run --hosts` (as root): agents on separate network stacks behind a router each.

Formation-wedge on three hosts (a hub host, two wings on 2 and 0.5 Mbit/s links) in lockstep
equals `simulate` bit for bit, also with a partition of one wing in the middle of the run;
a killed launcher's namespaces are swept by the next run.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest
from test_hosts import THREE_HOSTS, as_root
from test_runtime import ROOT, assert_same_states, cli, finish, leftovers, read_mcap, reference
from test_runtime import states as states_of

from testudo.analysis.reader import read_run
from testudo.analysis.timing import fates_of, timing_report
from testudo.logformat import names
from testudo.model.hosts_config import Host
from testudo.model.scenario import load_scenario
from testudo.network import hosts, netns, security
from testudo.network.session import Endpoints, free_port, open_session
from testudo.network.tls import make_test_ca

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"
STEPS, SEED = 40, 5
PARTITION_STEP, PARTITION_MS = 20, 500
STARTUP_S = 120.0
LIVE_STEPS = 150  # 15 s at --pace 10

pytestmark = [pytest.mark.zenoh, as_root]


def _file(tmp_path, extra: str = ""):
    path = tmp_path / "wedge-hosts.toml"
    path.write_text(WEDGE.read_text() + THREE_HOSTS + extra)
    return path


def _run(path, out, run_id: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        cli("run", str(path), "--hosts", "--steps", str(STEPS), "--seed", str(SEED),
            "--out", str(out), "--run-id", run_id, "--no-dashboard", "--quiet", *extra),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip


def _mine(run_id: str) -> list[str]:
    return [n for n in netns.namespaces() if netns.run_of(n) == run_id]


def _to_the_end(proc, run_id: str) -> tuple[str, list[str]]:
    """The run's output once it ended, and the namespaces then; its own deleted in any case
    (the safety net: a failed test must not leave them)."""
    try:
        text = finish(proc, timeout=240)
        return text, netns.namespaces()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        netns.delete(_mine(run_id))


@pytest.mark.parametrize(
    ("partition", "tls"), [(False, False), (True, False), (False, True)],
    ids=["plain", "partition", "tls"],
)  # fmt: skip
def test_three_hosts_in_lockstep_equal_simulate(tmp_path, partition, tls):
    extra, flags = "", []
    if tls:  # the hub listens on the test subnet on tls/ only: the wings' routers must use it
        first = hosts.plan("x", (), hosts.DEFAULT_SUBNET).address(0)
        ca = make_test_ca(tmp_path / "ca", hosts=[first])
        flags = ["--tls-cert", str(ca.server_certificate), "--tls-key", str(ca.server_key),
                 "--tls-ca", str(ca.ca_certificate)]  # fmt: skip
    if partition:
        extra = (f'[[attack.partition]]\nhost = "wing-b"\nstep = {PARTITION_STEP}\n'
                 f"ms = {PARTITION_MS}\n")  # fmt: skip
    path = _file(tmp_path, extra)
    before = netns.namespaces()
    run_id = f"pytesthosts{int(partition)}{int(tls)}"
    proc = _run(path, tmp_path / "run", run_id, *flags)
    text, after = _to_the_end(proc, run_id)
    assert proc.returncode == 0, text
    sc = load_scenario(path).with_overrides(steps=STEPS, seed=SEED)
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states_of(msgs), reference(sc, tmp_path))
    assert after == before
    assert leftovers(run_id) == []
    events = [m for m in msgs.get(("events",), []) if m["role"].startswith("host/")]
    if not partition:
        assert events == []
        return
    got = [(e["event"], e["role"]) for e in events]
    assert got == [("partitioned", "host/wing-b"), ("reconnected", "host/wing-b")]
    assert events[0]["step"] >= PARTITION_STEP
    assert events[1]["time"] - events[0]["time"] >= PARTITION_MS / 1000.0


def test_after_kill_9_of_the_launcher_the_next_run_removes_its_namespaces(tmp_path):
    path = _file(tmp_path)
    before = netns.namespaces()
    proc = _run(path, tmp_path / "killed", "pytestkilled")
    try:
        deadline = time.monotonic() + STARTUP_S
        while len(_mine("pytestkilled")) < 4:  # the switch and three hosts
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert len(_mine("pytestkilled")) == 4  # nothing could delete them
    again = _run(path, tmp_path / "next", "pytestnext")
    try:
        text = finish(again, timeout=240)
        after = netns.namespaces()  # before the safety net below
    finally:
        netns.delete(_mine("pytestkilled") + _mine("pytestnext"))
    assert again.returncode == 0, text
    assert "removed 4 namespaces left by a launcher that is gone" in text, text
    assert after == before
    deadline = time.monotonic() + 30  # the killed run's children watch their parent
    while leftovers("pytestkilled") and time.monotonic() < deadline:
        time.sleep(0.1)
    assert leftovers("pytestkilled") == []


def test_live_link_rate_and_partition_from_the_cli(tmp_path):
    """`testudo attack --link` reshapes a host's tbf; `--partition` cuts it, on the record;
    the lockstep run still equals simulate."""
    path = _file(tmp_path)
    out, run_id = tmp_path / "live", "pytestlive"
    proc = subprocess.Popen(
        cli("run", str(path), "--hosts", "--steps", str(LIVE_STEPS), "--seed", str(SEED),
            "--pace", "10",  # long enough for three `testudo attack` start-ups
            "--out", str(out), "--run-id", run_id, "--no-dashboard", "--quiet"),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    hub = f"unixsock-stream/{netns.OWNERS / run_id}.sock"
    env = {**os.environ, "TESTUDO_CREDENTIALS": str(out / "credentials" / "cli.cred")}

    def attack(*flags: str) -> subprocess.CompletedProcess:
        argv = cli("attack", "--connect", hub, "--run-id", run_id, "--wait", "60", *flags)
        return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=120)  # fmt: skip

    try:
        deadline = time.monotonic() + STARTUP_S
        while not (netns.OWNERS / f"{run_id}.sock").exists():  # the hub listens
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        bad = attack("--partition", "ground", "--ms", "100")
        assert bad.returncode == 2 and "'ground' is not a host of run" in bad.stderr
        done = attack("--link", "wing-a", "--rate-mbit", "3")
        assert done.returncode == 0, done.stderr
        shown = netns.ip("tc", "-n", f"testudo-{run_id}-sw", "qdisc", "show", "dev", "h1")
        deadline = time.monotonic() + 30  # the launcher applies it once the command is in
        while "rate 3Mbit" not in shown and time.monotonic() < deadline:
            time.sleep(0.05)
            shown = netns.ip("tc", "-n", f"testudo-{run_id}-sw", "qdisc", "show", "dev", "h1")
        assert "rate 3Mbit" in shown, shown
        done = attack("--partition", "wing-a", "--ms", "300")
        assert done.returncode == 0, done.stderr
        text = finish(proc, timeout=240)
        after = netns.namespaces()  # before the safety net below
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        netns.delete(_mine(run_id))
    assert proc.returncode == 0, text
    assert [n for n in after if netns.run_of(n) == run_id] == []
    msgs = read_mcap(out / "run.mcap")
    events = [(m["event"], m["role"]) for m in msgs.get(("events",), [])
              if m["role"].startswith("host/")]  # fmt: skip
    assert events == [("partitioned", "host/wing-a"), ("reconnected", "host/wing-a")]
    sc = load_scenario(path).with_overrides(steps=LIVE_STEPS, seed=SEED)
    assert_same_states(states_of(msgs), reference(sc, tmp_path))


_FORGER = """
import sys, time, zenoh
from testudo.logformat import names
from testudo.network import security
from testudo.network.session import Endpoints, open_session
run, hub = sys.argv[1], sys.argv[2]
s = open_session(Endpoints(connect=(hub,), config=security.client_config_from_env()))
own, forged = names.packets(run, "1"), names.packets(run, "2")
for k in range(400):
    s.put(forged, b"forged %d" % k)
    s.put(own, b"own %d" % k)
    time.sleep(0.01)
"""


def test_a_host_router_passes_its_agents_own_keys_and_stops_a_forgery(tmp_path):
    """The hub admits the wing's router as router-wing, granted its agents' keys (agents 1
    and 2 are both on the wing); the wing's router admits agent-1 on agent-1's keys only: a
    put of agent-1 on agent 2's key is stopped there, and never reaches the hub."""
    run = "pytestacl"
    roles = ["agent-1", "agent-2", "recorder", "router-wing"]
    creds = security.make_credentials(tmp_path, roles)
    (tmp_path / "routers.json").write_text(json.dumps({"router-wing": ["agent-1", "agent-2"]}))
    wing = ["agent-1", "agent-2"]
    wing_dict = security.write_dictionary(tmp_path / "wing.dict", creds, wing)
    port = free_port()
    sock = f"unixsock-stream/{tmp_path}/hub.sock"
    p = hosts.plan(run, (Host("g", (0,)), Host("wing", (1,))), hosts.DEFAULT_SUBNET)
    procs = []
    with hosts.hosts_network(p) as net:
        try:
            up = f"tcp/{p.address(0)}:{port}"
            procs.append(
                subprocess.Popen(
                    [
                        *net.exec_prefix(0),
                        *cli(
                            "router",
                            "--listen",
                            up,
                            "--listen",
                            sock,
                            "--run-id",
                            run,
                            "--auth",
                            str(creds.dictionary_file),
                            "--routers",
                            str(tmp_path / "routers.json"),
                        ),
                    ]
                )
            )
            procs.append(subprocess.Popen([*net.exec_prefix(1), *cli(
                "router", "--listen", f"tcp/127.0.0.1:{port}", "--connect", up, "--run-id", run,
                "--auth", str(wing_dict), "--uplink", hosts.HOST_IF)],
                env={**os.environ, **creds.env("router-wing")}))  # fmt: skip
            got: list[str] = []
            enough = threading.Event()

            def on(sample) -> None:
                got.append(str(sample.key_expr))
                if sum(k.endswith("/1/packets") for k in got) >= 50:
                    enough.set()

            deadline = time.monotonic() + STARTUP_S
            while True:
                try:
                    session = open_session(
                        Endpoints(connect=(sock,), config=creds.client_config("recorder"))
                    )
                    break
                except Exception:
                    assert time.monotonic() < deadline
                    time.sleep(0.1)
            sub = session.declare_subscriber(names.name(run, "**"), on)
            procs.append(subprocess.Popen(
                [*net.exec_prefix(1), sys.executable, "-c", _FORGER, run,
                 f"tcp/127.0.0.1:{port}"], env={**os.environ, **creds.env("agent-1")}))  # fmt: skip
            assert enough.wait(STARTUP_S), got[-5:]
            sub.undeclare()
            session.close()
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
    assert got and all(k == names.packets(run, "1") for k in got), sorted(set(got))


RT_PERIOD_MS, RT_STEPS, RT_CUT_STEP = 20.0, 200, 60
RECOVER_STEPS = 50  # 1 s after the reconnect: a retransmission of TCP's back-off or two
RECONNECT_S = 1.0  # the first packet after the port is up (measured: 0.03-0.25 s, docs/hosts.md)


def _cut_links(run):
    return [
        (e.sender, e.receiver) for e in run.scenario.edges if {e.sender, e.receiver} & {4, 5, 6}
    ]


def test_a_realtime_partition_cuts_the_hosts_links_for_its_steps_and_they_come_back(tmp_path):
    """At a 20 ms period a 500 ms cut of wing-b loses each of its links' packets for about
    25 consecutive steps from the cut (more until TCP's next retransmission, docs/hosts.md);
    analyze's per_host reports the cut, and the longest bursts are reported against d. After
    the reconnect the packets arrive again, the first within RECONNECT_S of the port's
    return, and once RECOVER_STEPS are past wing-b's links are on time at least half as
    often as wing-a's, which was never cut (the load of a 2-core machine makes both late)."""
    extra = f'[[attack.partition]]\nhost = "wing-b"\nstep = {RT_CUT_STEP}\nms = {PARTITION_MS}\n'
    path = tmp_path / "wedge-hosts.toml"
    path.write_text(WEDGE.read_text().replace("probability = 0.3", "probability = 0.0")
                    + THREE_HOSTS.replace("link = { rate_mbit = 0.5 }", "") + extra)  # fmt: skip
    out, run_id = tmp_path / "rt", "pytesthostsrt"
    proc = subprocess.Popen(
        cli("run", str(path), "--hosts", "--realtime", "--speed", repr(100.0 / RT_PERIOD_MS),
            "--steps", str(RT_STEPS), "--out", str(out), "--run-id", run_id,
            "--no-dashboard", "--quiet"),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    text, after = _to_the_end(proc, run_id)
    assert proc.returncode == 0, text
    assert [n for n in after if netns.run_of(n) == run_id] == []
    run = read_run(out / "run.mcap")
    t = timing_report(run)
    per_host = {h["host"]: h for h in t["per_host"]}
    assert per_host["wing-b"]["partitions"] == 1 and per_host["wing-a"]["partitions"] == 0
    cut, back = (e for e in run.other["events"] if e.role == "host/wing-b")
    assert (cut.event, back.event) == ("partitioned", "reconnected")
    fates, _ = fates_of(run)
    by_link = {}
    for f in fates:
        by_link.setdefault((f.sender, f.receiver), {})[f.step] = f
    expected = round(PARTITION_MS / RT_PERIOD_MS)  # 25 steps
    for link in _cut_links(run):  # every packet passes the hub's proxy: 4 -> 5 crosses twice
        on_time = {k for k, f in by_link[link].items() if f.fate == "on_time"}
        window = range(cut.step + 1, cut.step + int(0.8 * expected))
        assert not on_time & set(window), (link, sorted(on_time & set(window)))
    bursts = {r["receiver"]: r for r in t["per_receiver"]}
    assert bursts[4]["longest_burst"] >= 0.8 * expected and bursts[4]["bound_exceeded"]
    assert bursts[4]["burst_bound"] == run.scenario.attack.max_burst
    # the reconnect: the fates' clock is the receivers' (one machine); the cut began within a
    # period before the first packet of 0 -> 4 that was not on time
    began = min(f.sent_ns for k, f in by_link[(0, 4)].items()
                if k >= cut.step - 2 and f.fate != "on_time")  # fmt: skip
    port_up = began + (back.time - cut.time) * 1e9
    first = min(f.arrival_ns for link in _cut_links(run) for f in by_link[link].values()
                if f.sent_ns >= began and f.arrival_ns is not None)  # fmt: skip
    assert (first - port_up) / 1e9 < RECONNECT_S, (first - port_up) / 1e6
    late = range(back.step + RECOVER_STEPS, RT_STEPS)
    assert len(late) >= 20, (back.step, RT_STEPS)  # steps left to judge the links by

    def share(links, fate) -> float:
        got = [by_link[link].get(k) for link in links for k in late]
        return sum(f is not None and fate(f) for f in got) / len(got)

    arrived = share(_cut_links(run), lambda f: f.arrival_ns is not None)
    assert arrived >= 0.9, arrived  # late perhaps, but there
    links = [(e.sender, e.receiver) for e in run.scenario.edges]
    wing_a = [ln for ln in links if set(ln) & {1, 2, 3} and ln not in _cut_links(run)]
    on_b = share(_cut_links(run), lambda f: f.fate == "on_time")
    on_a = share(wing_a, lambda f: f.fate == "on_time")
    assert on_b > 0 and on_b >= 0.5 * on_a, (on_b, on_a)


def test_a_partition_longer_than_the_step_timeout_steps_without_the_host(tmp_path):
    """Lockstep, a 3 s cut of wing-b with --step-timeout 1: the proxy steps without agents 4-6,
    and proxy/step says so for those steps; the run ends normally and leaves nothing."""
    extra = '[[attack.partition]]\nhost = "wing-b"\nstep = 20\nms = 3000\n'
    path = _file(tmp_path, extra)
    before = netns.namespaces()
    run_id = "pytesthostslong"
    proc = _run(path, tmp_path / "run", run_id, "--step-timeout", "1")
    text, after = _to_the_end(proc, run_id)
    assert proc.returncode == 0, text
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    cut = next(m["step"] for m in msgs[("events",)] if m["event"] == "partitioned")
    without = {m["step"]: m["missing"] for m in msgs[("proxy", "step")] if m.get("missing")}
    assert without and min(without) >= cut
    assert all(set(ids) <= {4, 5, 6} for ids in without.values())
    assert any(set(ids) == {4, 5, 6} for ids in without.values())
    assert after == before


def test_ctrl_c_deletes_the_namespaces(tmp_path):
    path = _file(tmp_path)
    before = netns.namespaces()
    proc = _run(path, tmp_path / "int", "pytestint", "--pace", "5")
    try:
        deadline = time.monotonic() + STARTUP_S
        while not (tmp_path / "int" / "run.mcap").exists():  # the recorder is writing
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
            time.sleep(0.05)
        assert len(_mine("pytestint")) == 4
        proc.send_signal(signal.SIGINT)
        text = finish(proc, timeout=120)
        after = netns.namespaces()  # before the safety net below
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        netns.delete(_mine("pytestint"))
    assert proc.returncode == 130, text
    assert "interrupted" in text
    assert after == before


DASHBOARD_STEPS = 300  # 30 s at --pace 10: long enough for the dashboard's start-up


def test_the_dashboard_runs_on_the_first_host_and_the_machine_reaches_it(tmp_path):
    """The dashboard serves in the first host's namespace; the URL the run prints is the
    launcher's forward on the machine's loopback, and it answers with the dashboard's page."""
    out, run_id = tmp_path / "dash", "pytesthostsdash"
    proc = subprocess.Popen(
        cli("run", str(_file(tmp_path)), "--hosts", "--steps", str(DASHBOARD_STEPS),
            "--seed", str(SEED), "--pace", "10", "--out", str(out), "--run-id", run_id,
            "--quiet"),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()
    seen = []
    try:
        deadline = time.monotonic() + STARTUP_S
        while not (seen and seen[-1].startswith("dashboard: http")):
            seen.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
        url = seen[-1].split(" ", 1)[1].strip()
        inside = netns.pids(f"testudo-{run_id}-0")
        dash = [p for p in leftovers(run_id) if "dashboard" in p.cmdline()]
        assert dash and dash[0].pid in inside, (dash, inside)
        with urllib.request.urlopen(url, timeout=30) as page:  # from the machine's namespace
            assert page.status == 200
            assert b"<html" in page.read().lower()
        proc.send_signal(signal.SIGINT)  # the page is all this test wants
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        netns.delete(_mine(run_id))
    assert proc.returncode == 130, seen
    with pytest.raises(urllib.error.URLError):  # the forward closed with the run
        urllib.request.urlopen(url, timeout=5)


EXTERNAL = 5  # on wing-b: it joins through wing-b's router


def test_an_external_agent_joins_through_its_hosts_router(tmp_path):
    """`--external 5` on hosts: the run prints how to start agent 5 in wing-b's namespace, on
    wing-b's router, with its own credentials; started so, the run equals simulate."""
    path = _file(tmp_path)
    out, run_id = tmp_path / "ext", "pytesthostsext"
    proc = _run(path, out, run_id, "--external", str(EXTERNAL))
    proc_lines: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    threading.Thread(target=lambda: [proc_lines.put(ln) for ln in proc.stdout], daemon=True).start()
    seen: list[str] = []
    agent = None
    try:
        deadline = time.monotonic() + STARTUP_S
        want = f"run {run_id}: external agent {EXTERNAL} on host wing-b: "
        while not (seen and seen[-1].startswith(want)):
            seen.append(proc_lines.get(timeout=max(0.1, deadline - time.monotonic())).decode())
        cred, *command = seen[-1][len(want) :].split()
        assert cred.startswith("TESTUDO_CREDENTIALS=") and cred.endswith(f"agent-{EXTERNAL}.cred")
        assert command[:4] == ["ip", "netns", "exec", f"testudo-{run_id}-2"]
        assert command[4] == "testudo"
        env = {**os.environ, "TESTUDO_CREDENTIALS": cred.split("=", 1)[1]}
        agent = subprocess.run([*command[:4], *cli(*command[5:])], cwd=ROOT, env=env,
                               capture_output=True, text=True, timeout=240)  # fmt: skip
        proc.wait(timeout=240)
    finally:
        for p in (proc,):
            if p.poll() is None:
                p.kill()
                p.wait()
        netns.delete(_mine(run_id))
    while not proc_lines.empty():
        seen.append(proc_lines.get().decode())
    assert agent is not None and agent.returncode == 0, agent and agent.stderr
    assert proc.returncode == 0, "".join(seen)
    sc = load_scenario(path).with_overrides(steps=STEPS, seed=SEED)
    assert_same_states(states_of(read_mcap(out / "run.mcap")), reference(sc, tmp_path))
