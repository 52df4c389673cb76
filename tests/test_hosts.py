"""[[hosts]] and [[attack.partition]] at load, and the namespaces of `run --hosts` (as root).

The network tests make their own namespaces on the test subnet only, and the fixture deletes
whatever a failing test left (namespaces of this process's runs only).
"""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from testudo.agents.timing import DROPPED, LATE, ON_TIME
from testudo.analysis.timing import per_host
from testudo.frontend.bench import hosts as bench_hosts
from testudo.frontend.bench.figure import Context
from testudo.frontend.cli import main
from testudo.model.errors import HostsError, ScenarioError
from testudo.model.hosts_config import FRAME_BYTES, Host, Link
from testudo.model.scenario import parse_scenario
from testudo.network import hosts, netns

ROOT = Path(__file__).resolve().parents[1]
WEDGE = (ROOT / "scenarios" / "formation-wedge.toml").read_text()
SUBNET = hosts.DEFAULT_SUBNET
THREE_HOSTS = bench_hosts.HOSTS  # the bench's three hosts: one table for both
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI is)")


def wedge(extra: str) -> str:
    return WEDGE + extra


def test_hosts_load_frozen_and_a_file_without_them_has_none():
    sc = parse_scenario(wedge(THREE_HOSTS), "w.toml")
    assert [h.name for h in sc.hosts] == ["ground", "wing-a", "wing-b"]
    assert sc.hosts[1] == Host("wing-a", (1, 2, 3), Link(2.0, 32.0))
    assert sc.hosts[2].link.queue_bytes == 32 * 1024  # the default queue
    assert sc.hosts[0].link is None
    assert parse_scenario(WEDGE, "w.toml").hosts == ()


def test_partition_in_steps_lasts_steps_times_dt():
    sc = parse_scenario(wedge(THREE_HOSTS + '[[attack.partition]]\nhost = "wing-b"\n'
                              "step = 20\nsteps = 5\n"), "w.toml")  # fmt: skip
    (p,) = sc.partitions
    assert (p.host, p.step) == ("wing-b", 20)
    assert p.ms == pytest.approx(5 * sc.run.dt * 1000)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (("agents = [4, 5, 6]", "agents = [3, 4, 5, 6]"),
         r"w\.toml: hosts\[2\]\.agents: agent 3 is on two hosts \('wing-a' and 'wing-b'\)"),
        (("agents = [4, 5, 6]", "agents = [4, 5]"),
         r"w\.toml: hosts: agent\(s\) \[6\] are on no host"),
        (("rate_mbit = 0.5", "rate_mbit = 0.0"),
         r"w\.toml: hosts\[2\]\.link\.rate_mbit: must be positive"),
        (("rate_mbit = 0.5", "rate_mbit = -1.0"),
         r"w\.toml: hosts\[2\]\.link\.rate_mbit: must be positive"),
        (("queue_kb = 32", "queue_kb = 1"),
         rf"w\.toml: hosts\[1\]\.link\.queue_kb: 1 KiB is less than one packet "
         rf"\({FRAME_BYTES} bytes\)"),
        (("agents = [0]", "agents = [0, 9]"),
         r"w\.toml: hosts\[0\]\.agents: 9 is not an agent id"),
        (('name = "wing-b"', 'name = "wing-a"'),
         r"w\.toml: hosts\[2\]\.name: host 'wing-a' is named twice"),
    ],
)  # fmt: skip
def test_bad_hosts_are_one_line_naming_file_and_key(change, match):
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(wedge(THREE_HOSTS.replace(*change)), "w.toml")


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ('host = "wing-c"\nstep = 3\nms = 500',
         r"attack\.partition\[0\]\.host: 'wing-c' is not a host"),
        ('host = "ground"\nstep = 3\nms = 500',
         r"attack\.partition\[0\]\.host: 'ground' is the hub's host"),
        ('host = "wing-a"\nstep = 3', r"attack\.partition\[0\]: give one of ms and steps"),
        ('host = "wing-a"\nstep = 3\nms = 0',
         r"attack\.partition\.0\.ms: Input should be greater than 0"),
    ],
)  # fmt: skip
def test_bad_partitions_are_one_line(table, match):
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(wedge(THREE_HOSTS + f"[[attack.partition]]\n{table}\n"), "w.toml")


def test_a_partition_without_hosts_names_the_key():
    with pytest.raises(ScenarioError, match=r"'wing-a' is not a host \(none: the file has no"):
        parse_scenario(wedge('[[attack.partition]]\nhost = "wing-a"\nstep = 1\nms = 9\n'), "w")


def test_run_hosts_on_a_bad_file_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(wedge(THREE_HOSTS.replace("rate_mbit = 0.5", "rate_mbit = 0.0")))
    assert main(["run", str(bad), "--hosts", "--no-dashboard", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hosts[2].link.rate_mbit: must be positive" in err[0], err


@pytest.mark.process  # `ip netns` is asked
def test_run_hosts_without_hosts_table_or_admin_is_refused_with_exit_2(tmp_path, capsys,
                                                                     monkeypatch):  # fmt: skip
    plain = tmp_path / "plain.toml"
    plain.write_text(WEDGE)
    assert main(["run", str(plain), "--hosts", "--no-dashboard", "--quiet",
                 "--out", str(tmp_path / "a")]) == 2  # fmt: skip
    assert "has no [[hosts]] table" in capsys.readouterr().err
    three = tmp_path / "three.toml"
    three.write_text(wedge(THREE_HOSTS))
    before = netns.namespaces()
    monkeypatch.setattr(netns, "can_admin", lambda: False)
    assert main(["run", str(three), "--hosts", "--no-dashboard", "--quiet",
                 "--out", str(tmp_path / "b")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["testudo run: --hosts: needs root or CAP_NET_ADMIN (network namespaces, "
                   "veth and tc); it does not fall back to loopback"] or \
        "needs root or CAP_NET_ADMIN" in err[-1], err  # fmt: skip
    assert netns.namespaces() == before  # nothing made, nothing started


# --- the network (root) ---------------------------------------------------------------------


def _ours() -> list[str]:
    return [n for n in netns.namespaces() if (netns.run_of(n) or "").startswith("pytest")]


@pytest.fixture
def clean():
    yield
    netns.delete(_ours())


@as_root
@pytest.mark.process  # ip and tc
def test_a_subnet_in_use_is_refused_before_anything_is_made(clean):
    two = (Host("ground", (0,)), Host("wing", (1,)))
    before = netns.namespaces()
    with pytest.raises(HostsError, match=r"127\.0\.0\.0/30 is in use \(this machine's own "
                                         r"network has 127\.0\.0\.1/8\)"):  # fmt: skip
        hosts.build(hosts.plan("pytest-lo", two, "127.0.0.0/30"))
    assert netns.namespaces() == before
    with hosts.hosts_network(hosts.plan("pytest-a", two, SUBNET)):
        with pytest.raises(HostsError, match=r"is in use \(namespace pytest|is in use "
                                             r"\(namespace testudo-pytest-a-"):  # fmt: skip
            hosts.build(hosts.plan("pytest-b", two, SUBNET))
        assert not [n for n in netns.namespaces() if "pytest-b" in n]
    assert netns.namespaces() == before


@as_root
@pytest.mark.process  # ip and tc
def test_the_network_has_one_address_per_host_and_is_gone_after_close(clean):
    p = hosts.plan("pytest-net", (Host("g", (0,)), Host("a", (1,), Link(0.5, 64))), SUBNET)
    before = netns.namespaces()
    with hosts.hosts_network(p) as net:
        assert set(p.all) <= set(netns.namespaces())
        for i in range(2):
            got = netns._addresses(p.namespace(i))
            assert ipaddress.IPv4Interface(f"{p.address(i)}/24") in got
            assert all(a.ip.is_loopback or a.ip in p.subnet for a in got)
        for ns in p.all:  # no IPv6 (no link-local address): only the subnet and loopback
            links = json.loads(netns.ip("-n", ns, "-j", "addr", "show"))
            assert {a["family"] for link in links for a in link.get("addr_info", [])} <= {"inet"}
        qdisc = netns.ip("tc", "-n", p.switch, "qdisc", "show", "dev", "h1")
        assert "tbf" in qdisc and "rate 500Kbit" in qdisc
        assert net.exec_prefix(1) == ["ip", "netns", "exec", p.namespace(1)]
    assert netns.namespaces() == before


# A train of UDP datagrams through a 0.5 Mbit/s tbf link: the last one arrives when the link
# has sent the train minus the bucket, at the token rate (network/hosts.py, docs/hosts.md).
TRAIN = 40  # datagrams
PAYLOAD = 1000  # bytes each; on the wire + 42 (UDP 8, IP 20, Ethernet 14)
TBF_TOLERANCE = 0.10  # measured against predicted; the rest is scheduling (docs/hosts.md)
_RECEIVER = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 15999)); s.settimeout(20)
print("ready", flush=True)
for _ in range({n}):
    s.recv(4096)
print(time.monotonic_ns(), flush=True)
"""
_SENDER = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
t0 = time.monotonic_ns()
for _ in range({n}):
    s.sendto(b"x" * {size}, (sys.argv[1], 15999))
print(t0, flush=True)
"""


@as_root
@pytest.mark.process  # ip and tc
def test_a_half_megabit_link_delays_a_train_as_tbf_predicts(clean):
    link = Link(0.5, 64)
    p = hosts.plan("pytest-tbf", (Host("g", (0,)), Host("a", (1,), link)), SUBNET)
    with hosts.hosts_network(p) as net:
        rx = subprocess.Popen([*net.exec_prefix(0), sys.executable, "-c",
                               _RECEIVER.format(n=TRAIN), p.address(0)],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert rx.stdout.readline().strip() == "ready"
            tx = subprocess.run([*net.exec_prefix(1), sys.executable, "-c",
                                 _SENDER.format(n=TRAIN, size=PAYLOAD), p.address(0)],
                                capture_output=True, text=True, timeout=30, check=True)  # fmt: skip
            last = int(rx.stdout.readline())
        finally:
            rx.kill()
            rx.wait()
    took = (last - int(tx.stdout)) / 1e9
    wire = TRAIN * (PAYLOAD + 42)
    assert wire - hosts.burst_bytes(link) < link.queue_bytes  # nothing dropped by the queue
    predicted = (wire - hosts.burst_bytes(link)) / link.rate_bytes_s
    assert took == pytest.approx(predicted, rel=TBF_TOLERANCE), (took, predicted)


# A host sends a datagram every PING_S through a cut of CUT_S: what it sends after the port is
# up again must arrive at once, not at the next ARP solicitation (1 s apart by default: the
# gap then ended about 0.5 s after the link was up; hosts.ARP_RETRANS_MS).
PING_S, CUT_S, BACK_S = 0.005, 0.5, 0.25
_PINGER = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    s.sendto(b"x", (sys.argv[1], 15998))
    time.sleep({period})
"""
_LISTENER = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 15998)); s.settimeout(3)
print("ready", flush=True)
try:
    while True:
        s.recv(64)
        print(time.monotonic_ns(), flush=True)
except TimeoutError:
    pass
"""


@as_root
@pytest.mark.process  # ip
def test_after_a_partition_a_hosts_packets_flow_again_at_once(clean):
    p = hosts.plan("pytest-arp", (Host("g", (0,)), Host("a", (1,))), SUBNET)
    with hosts.hosts_network(p) as net:
        rx = subprocess.Popen([*net.exec_prefix(0), sys.executable, "-c", _LISTENER, p.address(0)],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert rx.stdout.readline().strip() == "ready"
            tx = subprocess.Popen([*net.exec_prefix(1), sys.executable, "-c",
                                   _PINGER.format(period=PING_S), p.address(0), "30"])  # fmt: skip
            assert rx.stdout.readline()  # the host's neighbour is known: its packets flow
            net.set_up("a", False)
            down = time.monotonic_ns()
            time.sleep(CUT_S)  # the cut's duration, not a wait for anything
            net.set_up("a", True)
            up = time.monotonic_ns()
            first = int(rx.stdout.readline())
            while first < down + PING_S * 4e9:  # those in flight when the port went down
                first = int(rx.stdout.readline())
        finally:
            for proc in (rx, tx):
                proc.kill()
                proc.wait()
    assert first - up < BACK_S * 1e9, (first - up) / 1e6


_STUBBORN = """
import signal, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(60)
"""


@as_root
@pytest.mark.process  # ip and tc
def test_sweep_removes_only_namespaces_whose_launcher_is_gone(clean, tmp_path):
    live = hosts.plan("pytest-live", (Host("g", (0,)), Host("a", (1,))), SUBNET)
    before = netns.namespaces()
    with hosts.hosts_network(live):
        dead = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        netns.ip("netns", "add", "testudo-pytest-dead-0")
        netns.OWNERS.joinpath("pytest-dead").write_text(f"{dead.pid} {netns._start_time(dead.pid)}")
        # an orphan in the dead run's namespace that ignores SIGTERM: SIGKILL after the deadline
        stray = subprocess.Popen(["ip", "netns", "exec", "testudo-pytest-dead-0", sys.executable,
                                  "-c", _STUBBORN], stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert stray.stdout.readline().strip() == "ready"
        assert "testudo-pytest-dead-0" not in netns.sweep()[0]  # its owner lives
        assert stray.poll() is None
        dead.kill()
        dead.wait()
        assert netns.sweep() == (["testudo-pytest-dead-0"], 1)
        assert stray.wait(timeout=10) == -signal.SIGKILL
        assert set(live.all) <= set(netns.namespaces())  # a live run's are kept
    assert netns.namespaces() == before


def test_per_host_counts_the_links_with_an_end_on_the_host():
    """A hand-made fate table: wing-b's links cut for CUT steps, one attack drop elsewhere."""
    sc = parse_scenario(wedge(THREE_HOSTS), "w.toml")
    steps, cut = 100, 25
    fate = np.full((steps, len(sc.edges)), ON_TIME, dtype=object)
    b = [j for j, e in enumerate(sc.edges) if e.sender in (4, 5, 6) or e.receiver in (4, 5, 6)]
    a_only = [j for j, e in enumerate(sc.edges) if j not in b and 1 in (e.sender, e.receiver)]
    fate[40 : 40 + cut, b] = LATE
    fate[10, a_only[0]] = DROPPED
    latency = [[1.0] * steps for _ in sc.edges]
    for j in b:
        latency[j][:cut] = [500.0] * cut
    got = {h["host"]: h for h in per_host(sc, fate, latency, {"wing-b": 1})}
    assert got["wing-b"]["missing_rate"] == pytest.approx(cut / steps)
    assert got["wing-b"]["late_rate"] == pytest.approx(cut / steps)
    assert got["wing-b"]["latency_ms_p99"] == pytest.approx(500.0)
    assert got["wing-b"]["partitions"] == 1 and got["wing-a"]["partitions"] == 0
    a_links = [j for j, e in enumerate(sc.edges) if {e.sender, e.receiver} & {1, 2, 3}]
    late_a = sum(1 for j in a_links if j in b) * cut
    passed_a = len(a_links) * steps - 1
    assert got["wing-a"]["late_rate"] == pytest.approx(late_a / passed_a)
    assert got["wing-a"]["missing_rate"] == pytest.approx((late_a + 1) / (len(a_links) * steps))


def test_the_hosts_bench_figures_are_ratios_against_loopback_in_the_same_run(tmp_path):
    """Canned measurements: the figure arithmetic, not the timing (the bench times it)."""
    ctx = Context(quick=True, scenario=tmp_path / "unused.toml")
    ctx.cache["hosts"] = {
        "loopback": {"steps_per_s": 100.0, "steps": 60},
        "hosts": {"steps_per_s": 30.0, "steps": 60},
        "per_host": [
            {"host": "ground", "latency_ms_p99": 9.0, "missing_rate": 0.1},
            {"host": "wing-b", "latency_ms_p99": 540.0, "missing_rate": 0.9},
            {"host": "wing-a", "latency_ms_p99": None, "missing_rate": 0.0},
        ],
        "late_rate": 0.5,
        "realtime_steps": 50,
    }
    ctx.cache["realtime"] = {20.0: {"latency_ms_p99": 6.0}}
    lock = bench_hosts.hosts_lockstep_steps_per_s(ctx)
    assert (lock.value, lock.baseline, lock.ratio) == (30.0, 100.0, pytest.approx(0.3))
    rt = bench_hosts.hosts_realtime_latency_ms_p99(ctx)
    assert (rt.value, rt.baseline, rt.ratio) == (540.0, 6.0, pytest.approx(90.0))
    assert "host wing-b" in rt.note
    ctx.cache["hosts"] = None  # no root: no figure, never a made-up number
    assert bench_hosts.hosts_lockstep_steps_per_s(ctx) is None
