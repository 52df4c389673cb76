"""Bad input and intruders on a live `testudo run`: malformed packets refused and
recorded by the proxy's guard, a rogue session refused by the run's router (credentials and
access control), loopback-only defaults, and clear one-line CLI errors."""

from __future__ import annotations

import json
import socket
import subprocess

import psutil
import pytest
from conftest import ROOT
from mcap.reader import make_reader
from test_faults import LiveRun, runs  # noqa: F401  (the fixture)
from test_runtime import assert_same_states, cli, read_mcap, reference, states

from testudo.logformat import names
from testudo.model.errors import EndpointError
from testudo.model.scenario import load_scenario
from testudo.network import security
from testudo.network.session import Endpoints, free_port, open_session, reliable_publisher

EX1 = ROOT / "scenarios" / "paper-example-1.toml"
pytestmark = pytest.mark.zenoh


def _json(obj) -> bytes:  # hand-built payloads: an intruder sends whatever it likes
    return json.dumps(obj).encode()


def read_tolerant(path) -> dict:
    """read_mcap that keeps the keys of payloads that are not JSON under "undecodable"."""

    msgs: dict = {"undecodable": []}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic in names.DERIVED_TOPICS:
                continue  # the recorder's Foxglove channels
            try:
                obj = json.loads(message.data)
            except ValueError:
                msgs["undecodable"].append(channel.topic)
                continue
            msgs.setdefault(names.parse(channel.topic)[1], []).append(obj)
    return msgs


def test_malformed_packets_are_refused_recorded_and_change_nothing(tmp_path, runs):  # noqa: F811
    T, rid = 300, "fbad"
    sc = load_scenario(EX1).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--no-auth", scenario=EX1)
    runs.append(r)
    leader = r.watch(names.packets(rid, "0"))  # a small fleet: one process per agent
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    first = leader.get(timeout=60)
    pub2 = reliable_publisher(r.session, names.packets(rid, "2"))
    pub0 = reliable_publisher(r.session, names.packets(rid, "0"))
    pub99 = reliable_publisher(r.session, names.packets(rid, "99"))
    good = {"step": 0, "sender": 2, "x_hat": [0.0] * sc.dynamics.n, "u_prev": [0.0]}

    def batch(**packet) -> bytes:
        return _json({"step": 0, "packets": [{**good, **packet}]})

    sent = {
        "not_json": (pub2, b"\xff\x00garbage"),
        "schema": (pub2, b'{"step": 1}'),
        "non_finite": (pub2, batch(step=10**6, x_hat=[None] * 2)),
        "not_hosted": (pub2, batch(sender=3, step=10**6)),
        "unknown": (pub99, batch(sender=99, step=10**6)),
        "future": (pub2, batch(step=10**6)),
    }
    for pub, payload in sent.values():
        pub.put(payload)
    r.until(step_key, lambda m: m["step"] >= 1, timeout=60)
    pub0.put(_json(first))  # step 0 again, once the proxy is past it: "past"
    # Copies of the leader's newest packets: it runs up to LEAD steps ahead of the proxy, so a
    # copy is a "duplicate" while the proxy still collects that step and "past" after; which
    # one is timing (tests/test_guard.py pins each code). Either way it is refused and the
    # run is unchanged.
    for _ in range(5):
        pub0.put(_json(leader.get(timeout=30)))
    out = r.finish()
    assert r.proc.returncode == 0, out
    msgs = read_tolerant(r.out / "run.mcap")
    assert msgs.pop("undecodable") == [names.packets(rid, "2")]  # the garbage is on the record
    # so are the batches that do not split or forge (whole, on their keys), and nothing else
    assert (
        len(msgs[("process", "2", "packets")]) == 2 and len(msgs[("process", "99", "packets")]) == 1
    )
    assert not [p for p in msgs if p[0] == "agent" and not 0 <= int(p[1]) < len(sc.agents)]
    assert_same_states(states(msgs), reference(sc, tmp_path))
    rejected = msgs[("proxy", "rejected")]
    codes = [m["code"] for m in rejected]
    rest = list(codes)
    for code in sent:
        rest.remove(code)  # each malformed payload refused exactly once, with its code
    assert len(rest) == 6 and "past" in rest and set(rest) <= {"past", "duplicate"}, codes
    assert all(m["key"].startswith(f"testudo/{rid}/process/") for m in rejected)
    summary = msgs[("proxy", "summary")][0]
    assert sum(summary["rejected"].values()) == len(codes)


def test_rogue_session_cannot_inject_impersonate_or_stop_attacks(tmp_path, runs):  # noqa: F811
    T, rid = 250, "frogue"
    sc = load_scenario(EX1).with_overrides(steps=T)
    r = LiveRun(tmp_path, rid, "--steps", str(T), "--pace", "50", "--acl-log", scenario=EX1)
    runs.append(r)
    step_key = names.proxy_step(rid)
    r.watch(step_key)
    r.until(step_key, lambda m: m["step"] >= 5, timeout=60)
    hub = f"tcp/127.0.0.1:{r.port}"
    router = r.child("router")
    listening = [c.laddr.ip for c in router.net_connections() if c.status == psutil.CONN_LISTEN]
    assert listening == ["127.0.0.1"], listening
    # no credentials, a guessed password: the router refuses the session
    with pytest.raises(EndpointError, match="cannot open a Zenoh client session"):
        open_session(Endpoints(connect=(hub,)))
    guess = security._user_fragment("agent-5", "guess")
    with pytest.raises(EndpointError, match="cannot open"):
        open_session(Endpoints(connect=(hub,), config=guess))
    # agent 5's own credentials (a stolen file): only its own keys
    cred = security.client_config_from_file(r.out / "credentials" / "agent-5.cred")
    rogue = open_session(Endpoints(connect=(hub,), config=cred))
    try:
        fake = {"step": 0, "receiver": 4, "packets": [], "dropped": []}
        rogue.put(names.inboxes(rid, "4"), _json({"step": 0, "inboxes": [fake]}))
        rogue.put(names.packets(rid, "2"), _json({"step": 30, "packets": [{"step": 30,
                  "sender": 2, "x_hat": [1e6, 1e6], "u_prev": [0.0]}]}))  # fmt: skip
        rogue.put(names.attack_control(rid), _json({"op": "stop_all"}))
    finally:
        rogue.close()
    out = r.finish()
    assert r.proc.returncode == 0, out
    msgs = read_mcap(r.out / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))  # nothing arrived
    assert ("proxy", "applied") not in msgs and ("proxy", "rejected") not in msgs
    log = (r.out / "logs" / "router.log").read_text(errors="replace")
    denied = {(d.username, d.key) for d in security.acl_denials(log) if d.message == "Put"}
    for key in (names.inboxes(rid, "4"), names.packets(rid, "2"), names.attack_control(rid)):
        assert ("agent-5", key) in denied, key
    refused = security.refused_logins(log)
    assert "Expected extension" in refused and "Invalid password" in refused


def one_line_error(argv: list[str], match: str, timeout: float = 60) -> None:
    res = subprocess.run(cli(*argv), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert res.returncode != 0, res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_cli_faults_fail_with_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        one_line_error(["run", str(EX1), "--out", str(tmp_path / "r"), "--port", str(port),
                        "--no-dashboard", "--quiet"], "the hub did not start")  # fmt: skip
    dead = f"tcp/127.0.0.1:{free_port()}"
    one_line_error(["attack", "--connect", dead, "--run-id", "x", "--stop-all"], dead)
    one_line_error(["run", str(tmp_path / "nope.toml"), "--no-dashboard"], "nope.toml")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    one_line_error(["analyze", str(junk)], "junk.mcap")
