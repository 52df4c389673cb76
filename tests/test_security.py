"""A run's router admits only its own processes and each only on its own keys; TLS works.

The router runs in its own process with the ACL log on (security.ACL_LOG), as a run's router
would, so each refusal is visible in its log. "Nothing arrives" is proven by order: the rogue
puts first, the test waits until the router's log shows each one denied, then a legitimate
sentinel on the same key must arrive and be the only thing the listener ever got.
"""

from __future__ import annotations

import json
import os
import queue
import select
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from test_faults import LiveRun, runs  # noqa: F401  (the fixture)
from test_runtime import EX1, assert_same_states, read_mcap, reference, states

from testudo.logformat import names
from testudo.model.errors import EndpointError
from testudo.model.messages import Packet, PacketBatch, decode, encode
from testudo.model.scenario import load_scenario
from testudo.network import security
from testudo.network.agent_host import AgentHost
from testudo.network.role import Lifetime, fetch_scenario, open_client
from testudo.network.session import Endpoints, free_port, open_session, reliable_publisher
from testudo.network.tls import make_test_ca, tls_connect_config, tls_listen_config

pytestmark = pytest.mark.zenoh

RUN = "sec1"
ROLES = [f"agent-{i}" for i in range(1, 7)] + list(security.SERVICE_ROLES)
DEADLINE = 10.0

# The router process: config fragments from a JSON file, "ready" on stderr (zenoh's log goes
# to stdout), exit at stdin EOF.
ROUTER = r"""
import json, os, sys
import zenoh
from testudo.network.session import Endpoints, open_session
zenoh.init_log_from_env_or("error")
frags = json.load(open(sys.argv[2]))
ep = Endpoints(listen=(sys.argv[1],), mode="router", config=tuple(map(tuple, frags)))
s = open_session(ep)
print("ready", file=sys.stderr, flush=True)
sys.stdin.read()
s.close()
os._exit(0)
"""


class Router:
    """A router subprocess with the ACL log on, and its log."""

    def __init__(self, tmp: Path, endpoint: str, config: security.Fragment) -> None:
        cfg = tmp / "router-config.json"
        cfg.write_text(json.dumps(config))
        self.log = tmp / "router.log"
        env = {**os.environ, "RUST_LOG": security.ACL_LOG, "NO_COLOR": "1"}
        with self.log.open("w") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", ROUTER, endpoint, str(cfg)],
                stdin=subprocess.PIPE,
                stdout=log,
                stderr=subprocess.PIPE,
                text=True,
                cwd=Path(__file__).resolve().parent.parent,
                env=env,
            )
        ready, _, _ = select.select([self.proc.stderr], [], [], DEADLINE)
        line = self.proc.stderr.readline() if ready else ""
        if line.strip() != "ready":
            self.stop()
            pytest.fail(f"router did not start: {line}{self.proc.stderr.read()[-2000:]}")

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_log(self, found: Callable[[str], bool], what: str) -> str:
        """Wait (with a deadline) until the router's log satisfies `found`."""
        end = time.monotonic() + DEADLINE
        while time.monotonic() < end:
            text = self.text()
            if found(text):
                return text
            time.sleep(0.02)  # polling a file that another process writes; not a sync by sleep
        pytest.fail(f"router log never showed {what}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=DEADLINE)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def creds(tmp_path: Path) -> security.Credentials:
    return security.make_credentials(tmp_path / "run", ROLES)


@pytest.fixture
def router(tmp_path: Path, creds: security.Credentials) -> Iterator[tuple[Router, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = Router(tmp_path, endpoint, security.router_config(creds, RUN))
    try:
        yield r, endpoint
    finally:
        r.stop()


class Sessions:
    """Client sessions opened in a test, all closed at the end."""

    def __init__(self, endpoint: str, creds: security.Credentials) -> None:
        self.endpoint, self.creds, self.open = endpoint, creds, []

    def __call__(self, role: str) -> zenoh.Session:
        ep = Endpoints(connect=(self.endpoint,), config=self.creds.client_config(role))
        s = open_session(ep)
        self.open.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.open):
            s.close()


@pytest.fixture
def sessions(router, creds) -> Iterator[Sessions]:
    s = Sessions(router[1], creds)
    try:
        yield s
    finally:
        s.close()


class Listener:
    """Everything that arrives on one key, in a queue."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.got: queue.Queue[bytes] = queue.Queue()
        self.sub = session.declare_subscriber(key, lambda s: self.got.put(s.payload.to_bytes()))

    def next(self) -> bytes:
        try:
            return self.got.get(timeout=DEADLINE)
        except queue.Empty:
            pytest.fail("nothing arrived before the deadline")

    def rest(self) -> list[bytes]:
        out = []
        while not self.got.empty():
            out.append(self.got.get_nowait())
        return out


def _wait_matched(pub: zenoh.Publisher) -> None:
    """Wait until the router has told the publisher about a subscriber (declare is async)."""
    end = time.monotonic() + DEADLINE
    while not pub.matching_status.matching:
        if time.monotonic() > end:
            pytest.fail(f"no subscriber matched {pub.key_expr}")
        time.sleep(0.01)


# --- credentials files ------------------------------------------------------------------------


def test_credentials_files_are_private_and_distinct(tmp_path: Path) -> None:
    creds = security.make_credentials(tmp_path, ["agent-3", "proxy", "cli"])
    lines = creds.dictionary_file.read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["agent-3", "proxy", "cli"]
    assert len({ln.split(":")[1] for ln in lines}) == 3  # one random password each
    for f in [creds.dictionary_file, *creds.files.values()]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert stat.S_IMODE((tmp_path / "credentials").stat().st_mode) == 0o700
    env = creds.env("proxy")
    assert creds.passwords["proxy"] not in json.dumps(env)  # only a path goes to the child
    frag = dict(security.client_config_from_env(env))
    assert json.loads(frag["transport/auth/usrpwd/user"]) == "proxy"
    assert json.loads(frag["transport/auth/usrpwd/password"]) == creds.passwords["proxy"]
    assert security.client_config_from_env({}) == ()


def test_bad_roles_and_credentials_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="role 'agent-x'"):
        security.make_credentials(tmp_path, ["agent-x"])
    with pytest.raises(ValueError, match="each role once"):
        security.make_credentials(tmp_path, ["proxy", "proxy"])
    creds = security.make_credentials(tmp_path, ["proxy"])
    with pytest.raises(EndpointError, match="'clock' has no credentials"):
        creds.client_config("clock")
    bad = tmp_path / "bad.cred"
    bad.write_text("no-colon-here\n")
    with pytest.raises(EndpointError, match="expected one line user:password"):
        security.client_config_from_env({security.CREDENTIALS_ENV: str(bad)})
    with pytest.raises(EndpointError, match="cannot read"):
        security.client_config_from_file(tmp_path / "missing.cred")


def test_acl_gives_an_agent_only_its_own_put_keys() -> None:
    acl = security.access_control(RUN, ["agent-3", "recorder"])
    assert acl["default_permission"] == "deny"
    puts = {
        p["subjects"][0]: [
            k
            for r in acl["rules"]
            if r["id"] in p["rules"] and "put" in r["messages"] and r["flows"] == ["ingress"]
            for k in r["key_exprs"]
        ]
        for p in acl["policies"]
    }
    timing = [names.packet_fate(RUN, 3), names.agent_step(RUN, 3), names.applied(RUN, "agent/3")]
    assert puts == {"agent-3": [names.packets(RUN, "3"), names.states(RUN, "3"), *timing],
                    "recorder": []}  # fmt: skip
    packed = security.access_control(RUN, ["agent-1..3"])
    packed_puts = [
        k
        for r in packed["rules"]
        if "put" in r["messages"] and r["flows"] == ["ingress"]
        for k in r["key_exprs"]
    ]
    per = [k for i in (1, 2, 3) for k in (names.packet_fate(RUN, i), names.agent_step(RUN, i),
                                          names.applied(RUN, f"agent/{i}"))]  # fmt: skip
    assert packed_puts == [names.packets(RUN, "1..3"), names.states(RUN, "1..3"), *per]


# --- the run's router -------------------------------------------------------------------------


def test_proxy_delivers_to_an_agent_inbox(sessions: Sessions) -> None:
    agent4 = Listener(sessions("agent-4"), names.inboxes(RUN, "4"))
    pub = reliable_publisher(sessions("proxy"), names.inboxes(RUN, "4"))
    _wait_matched(pub)
    pub.put(b'{"step": 0}')
    assert agent4.next() == b'{"step": 0}'


def test_refused_logins(router: tuple[Router, str], creds: security.Credentials) -> None:
    r, endpoint = router
    wrong = Endpoints(connect=(endpoint,), config=security._user_fragment("agent-2", "guess"))
    unknown = Endpoints(connect=(endpoint,), config=security._user_fragment("mallory", "x"))
    anonymous = Endpoints(connect=(endpoint,))
    for ep in (wrong, unknown, anonymous):
        with pytest.raises(EndpointError, match="cannot open a Zenoh client session at tcp/127"):
            open_session(ep).close()
    want = ["Invalid password", "Invalid user", "Expected extension"]
    text = r.wait_log(lambda t: len(security.refused_logins(t)) >= 3, "three refused logins")
    assert security.refused_logins(text) == want


def test_rogue_agent_cannot_inject_impersonate_or_switch_attacks(
    router: tuple[Router, str], sessions: Sessions
) -> None:
    r = router[0]
    proxy = sessions("proxy")
    inbox4 = Listener(sessions("agent-4"), names.inboxes(RUN, "4"))
    packet5 = Listener(proxy, names.packets(RUN, "5"))
    packet2 = Listener(proxy, names.packets(RUN, "2"))
    attack = Listener(proxy, names.attack_control(RUN))
    rogue = sessions("agent-2")
    spy = Listener(sessions("agent-2"), names.inboxes(RUN, "4"))  # not its own: refused
    # Positive control: agent 2's own packet key works, so its session is live.
    own = reliable_publisher(rogue, names.packets(RUN, "2"))
    _wait_matched(own)
    own.put(b"own packet")
    assert packet2.next() == b"own packet"

    fake = b'{"step":1,"receiver":4,"packets":[{"step":1,"sender":1,"x_hat":[9e9],"u_prev":[0]}]}'
    targets = [names.inboxes(RUN, "4"), names.packets(RUN, "5"), names.attack_control(RUN)]
    rogue.put(targets[0], fake)
    rogue.put(targets[1], b'{"step":1,"sender":5,"x_hat":[9e9, 0],"u_prev":[0]}')
    rogue.put(targets[2], b'{"op":"stop_all"}')

    def denied(text: str) -> set[str]:
        return {
            d.key
            for d in security.acl_denials(text)
            if d.username == "agent-2" and d.message == "Put" and d.flow == "ingress"
        }

    r.wait_log(lambda t: set(targets) <= denied(t), "agent-2's three puts denied")
    # The router has dropped all three; now the legitimate writers of those keys speak.
    for role, key, listener in [
        ("proxy", targets[0], inbox4),
        ("agent-5", targets[1], packet5),
        ("dashboard", targets[2], attack),
    ]:
        pub = reliable_publisher(proxy if role == "proxy" else sessions(role), key)
        _wait_matched(pub)
        pub.put(b"sentinel")
        assert listener.next() == b"sentinel", key
    for listener in (inbox4, packet5, attack, packet2, spy):
        assert listener.rest() == []  # the spy got not even the sentinel


def test_recorder_reads_everything_and_publishes_nothing(
    router: tuple[Router, str], sessions: Sessions
) -> None:
    r = router[0]
    everything = Listener(sessions("recorder"), names.name(RUN, "**"))
    # A second recorder session: a session's own subscribers get its puts locally, unrouted.
    sessions("recorder").put(names.states(RUN, "1"), b"forged state")
    r.wait_log(
        lambda t: any(d.username == "recorder" for d in security.acl_denials(t)),
        "the recorder's put denied",
    )
    tick = reliable_publisher(sessions("agent-1"), names.states(RUN, "1"))
    _wait_matched(tick)
    tick.put(b'{"step": 0}')
    assert everything.next() == b'{"step": 0}'
    assert everything.rest() == []


def test_runtime_flows_pass_the_acl(router: tuple[Router, str], sessions: Sessions) -> None:
    """Liveliness watch, scenario query and the clock tick, as the runtime uses them."""
    r = router[0]
    clock = sessions("clock")
    ups: queue.Queue[str] = queue.Queue()
    watch = clock.liveliness().declare_subscriber(
        names.alive(RUN, "**"), lambda s: ups.put(str(s.key_expr)), history=True
    )
    launcher = sessions("launcher")
    served = launcher.declare_queryable(
        names.scenario_key(RUN), lambda q: q.reply(q.key_expr, b"toml text")
    )
    agent = sessions("agent-4")
    token = agent.liveliness().declare_token(names.alive(RUN, "agent/4"))
    forged = agent.liveliness().declare_token(names.alive(RUN, "proxy"))  # not agent 4's
    assert ups.get(timeout=DEADLINE) == names.alive(RUN, "agent/4")
    replies = list(agent.get(names.scenario_key(RUN), timeout=DEADLINE))
    assert [bytes(x.ok.payload.to_bytes()) for x in replies] == [b"toml text"]
    tick = Listener(agent, names.clock_tick(RUN))
    pub = reliable_publisher(clock, names.clock_tick(RUN))
    _wait_matched(pub)
    pub.put(b"tick")
    assert tick.next() == b"tick"
    r.wait_log(
        lambda t: any(
            d.username == "agent-4" and d.key == names.alive(RUN, "proxy")
            for d in security.acl_denials(t)
        ),
        "agent-4's forged proxy token denied",
    )
    assert ups.empty()  # the forged "proxy" token never reached the watcher
    for d in (forged, token, served, watch):
        d.undeclare()


# --- TLS --------------------------------------------------------------------------------------


def test_tls_router_admits_only_clients_that_trust_its_ca(tmp_path: Path) -> None:
    ca = make_test_ca(tmp_path / "tls")
    other = make_test_ca(tmp_path / "other")
    creds = security.make_credentials(tmp_path / "run", ["agent-1", "proxy"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = Router(tmp_path, endpoint, tls_listen_config(ca) + security.router_config(creds, RUN))
    opened: list[zenoh.Session] = []
    try:

        def client(role: str, ca_file: Path | None) -> zenoh.Session:
            tls = tls_connect_config(ca_file) if ca_file else ()
            ep = Endpoints(connect=(endpoint,), config=tls + creds.client_config(role))
            opened.append(open_session(ep))
            return opened[-1]

        inbox = Listener(client("agent-1", ca.ca_certificate), names.inboxes(RUN, "1"))
        pub = reliable_publisher(client("proxy", ca.ca_certificate), names.inboxes(RUN, "1"))
        _wait_matched(pub)
        pub.put(b"over tls")
        assert inbox.next() == b"over tls"
        for ca_file in (None, other.ca_certificate):
            with pytest.raises(
                EndpointError, match=f"cannot open a Zenoh client session at {endpoint}"
            ):
                client("agent-1", ca_file)
    finally:
        for s in opened:
            s.close()
        router.stop()


def test_make_test_ca_names_extra_hosts(tmp_path: Path) -> None:
    ca = make_test_ca(tmp_path, hosts=["10.1.2.3", "lab-pc"])
    out = subprocess.run(
        ["openssl", "x509", "-in", str(ca.server_certificate), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for want in ("DNS:localhost", "IP Address:127.0.0.1", "IP Address:10.1.2.3", "DNS:lab-pc"):
        assert want in out
    assert stat.S_IMODE(ca.server_key.stat().st_mode) == 0o600
    verify = subprocess.run(
        ["openssl", "verify", "-CAfile", str(ca.ca_certificate), str(ca.server_certificate)],
        capture_output=True,
        text=True,
    )
    assert verify.returncode == 0, verify.stderr


def test_packed_agent_usernames_stay_short_and_round_trip() -> None:
    for ids in ([3], [1, 2, 3], [1, 2, 3, 7], [1, 3, 5], list(range(1, 1001))):
        role = security.agent_role(ids)
        assert security.role_ids(role) == sorted(ids)
        assert security.check_role(role) == role
    assert security.agent_role(range(1, 1001)) == "agent-1..1000"
    assert security.agent_role([1, 2, 3, 7]) == "agent-1..3-7"


# --- the process is the principal: a packet for an agent it does not host -----------------------


class _Forger:
    """A publisher that adds to every packet batch a forged packet of agent `victim`'s, for a
    step ahead of the batch's (so that it reaches the proxy before the victim's own)."""

    def __init__(self, pub: zenoh.Publisher, victim: int, n: int, m: int) -> None:
        self.pub, self.victim, self.n, self.m = pub, victim, n, m
        self.forged = 0

    def put(self, data: bytes, **kw) -> None:
        batch = decode(data, PacketBatch)
        fake = Packet(batch.step + 2, self.victim, [1e6] * self.n, [1e6] * self.m)
        self.pub.put(encode(PacketBatch(batch.step, [*batch.packets, fake])), **kw)
        self.forged += 1


def test_a_process_forging_a_packet_for_an_agent_it_does_not_host_has_no_effect(
    tmp_path,
    runs,  # noqa: F811
):
    T, rid = 40, "forge"
    sc = load_scenario(EX1).with_overrides(steps=T)
    rogue = 3  # an external process of its own; the victim is heard by someone
    victim = next(s for r in sc.agent_ids for s, _ in sc.in_neighbours(r) if s != rogue)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "40", "--external", str(rogue),
                "--agents-per-process", "3", scenario=EX1)  # fmt: skip
    runs.append(r)
    cred = r.out / "credentials" / f"agent-{rogue}.cred"  # the external process's own
    ep = Endpoints(connect=(f"tcp/127.0.0.1:{r.port}",),
                   config=security.client_config_from_file(cred))  # fmt: skip
    session = open_client(ep, timeout=30)
    try:
        served = fetch_scenario(session, rid)
        life = Lifetime(watch_parent=False)
        host = AgentHost(session, rid, served, (rogue,), life)
        forger = _Forger(host._pub_packets, victim, sc.dynamics.n, sc.dynamics.m)
        host._pub_packets = forger  # every batch it puts holds one forgery
        try:
            assert host.run()
        finally:
            host.close()
    finally:
        session.close()
    out = r.finish()
    assert r.proc.returncode == 0, out
    msgs = read_mcap(r.out / "run.mcap")
    # no effect: every state is the simulator's, bit for bit, and the victim's packets are its own
    assert_same_states(states(msgs), reference(sc, tmp_path))
    assert all(p["x_hat"][0] != 1e6 for p in msgs[("agent", str(victim), "packet")])
    refused = [m for m in msgs[("proxy", "rejected")] if m["code"] == "not_hosted"]
    assert len(refused) == forger.forged == T
    assert {m["key"] for m in refused} == {names.packets(rid, str(rogue))}
    summary = msgs[("proxy", "summary")][-1]
    assert summary["rejected"] == {"not_hosted": T}
    # the forger's batches are on the record whole (its own packet split out as well)
    assert len(msgs[("process", str(rogue), "packets")]) == T
    assert len(msgs[("agent", str(rogue), "packet")]) == T
