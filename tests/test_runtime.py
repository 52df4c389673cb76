"""`testudo run` end to end: separate processes over Zenoh against the in-process simulator."""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import ROOT
from mcap.reader import make_reader

from testudo.agents.dos import AttackModel
from testudo.agents.witness import witness_scenario
from testudo.agents.worst_case import Witness
from testudo.analysis.reader import read_run
from testudo.frontend.commands.router import router
from testudo.frontend.errors import UsageError
from testudo.logformat import names
from testudo.model.messages import ScenarioReply, decode
from testudo.model.scenario import load_scenario
from testudo.network.role import open_client
from testudo.network.session import CLIENT_RETRY, Endpoints, free_port, zenoh_config
from testudo.network.simulated import record_run

EX1 = ROOT / "scenarios" / "paper-example-1.toml"
EX2 = ROOT / "scenarios" / "paper-example-2.toml"
pytestmark = pytest.mark.zenoh


def cli(*args: str) -> list[str]:
    return [sys.executable, "-P", "-m", "testudo", *args]


_LAUNCHED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_launcher_outlives_its_test():
    """A failing test must not leave a run behind (the launcher stops its children on SIGINT)."""
    yield
    while _LAUNCHED:
        proc = _LAUNCHED.pop()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()  # its children watch their parent and exit too
                proc.wait(timeout=10)


def launch(
    scenario: Path, out: Path, run_id: str, *extra: str, dashboard: bool = False
) -> subprocess.Popen:
    argv = cli("run", str(scenario), "--out", str(out), "--run-id", run_id, "--quiet", *extra)
    argv += ["--no-auth"]  # these tests open their own sessions without credentials
    argv += [] if dashboard else ["--no-dashboard"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _LAUNCHED.append(proc)
    return proc


def finish(proc: subprocess.Popen, timeout: float = 90.0) -> str:
    out, _ = proc.communicate(timeout=timeout)
    return out.decode()


def read_mcap(path: Path) -> dict[tuple[str, ...], list[dict]]:
    """Messages by key parts after the run id (e.g. ("agent", "3", "state")), in log order."""
    msgs: dict[tuple[str, ...], list[dict]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic in names.DERIVED_TOPICS:
                continue  # the recorder's Foxglove channels (tests/test_foxglove.py)
            _, parts = names.parse(channel.topic)
            msgs.setdefault(parts, []).append(json.loads(message.data))
    return msgs


def states(msgs) -> dict[str, np.ndarray]:
    """Arrays [step, agent, comp] of x, z, x_hat, u from the state channels."""
    agents = sorted(int(p[1]) for p in msgs if p[0] == "agent" and p[2] == "state")
    out = {}
    for field in ("x", "z", "x_hat", "u"):
        per_agent = []
        for i in agents:
            recs = sorted(msgs[("agent", str(i), "state")], key=lambda m: m["step"])
            assert [m["step"] for m in recs] == list(range(len(recs))), "steps missing"
            per_agent.append([m[field] for m in recs])
        out[field] = np.array(per_agent).transpose(1, 0, 2)
    return out


def reference(sc, tmp_path: Path) -> dict[str, np.ndarray]:
    path = tmp_path / "sim.mcap"
    record_run(sc, path)
    return states(read_mcap(path))


def assert_same_states(got: dict, want: dict) -> None:
    """Bit for bit: the processes run the simulator's code on the same numbers."""
    for field in want:
        assert got[field].shape == want[field].shape, field
        np.testing.assert_array_equal(got[field], want[field], err_msg=field)


def leftovers(run_id: str) -> list[psutil.Process]:
    """Processes whose command line names this run (they all take --run-id)."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        named = any(a == "--run-id" and b == run_id for a, b in itertools.pairwise(cmd))
        if named and p.pid != os.getpid():
            found.append(p)
    return [p for p in found if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


def no_attack_scenario(tmp_path: Path) -> Path:
    text = EX1.read_text().replace("probability = 0.6", "probability = 0.0")
    assert "probability = 0.0" in text
    path = tmp_path / "no-attack.toml"
    path.write_text(text)
    return path


def test_run_matches_simulator_with_attacks_and_leaves_nothing(tmp_path):
    sc = load_scenario(EX1).with_overrides(steps=60)
    proc = launch(EX1, tmp_path / "run", "eqattack", "--steps", "60", dashboard=True)
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    # the attack decisions are the simulator's too, step by step
    model = AttackModel(sc)
    want = [list(model.decide(k).attacked) for k in range(60)]
    assert [m["attacked"] for m in msgs[("proxy", "step")]] == want
    assert any(want), "the seed attacks nobody: the comparison would be weak"
    assert "messages recorded" in out and leftovers("eqattack") == []


def test_run_with_attacks_packed_equals_the_simulator(tmp_path):
    sc = load_scenario(EX1).with_overrides(steps=60, seed=4)
    proc = launch(EX1, tmp_path / "run", "eqpacked", "--steps", "60", "--seed", "4",
                  "--agents-per-process", "3")  # fmt: skip
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    assert sum(m["dropped"] for m in msgs[("proxy", "step")]) > 0, "no attack: a weak test"
    # the record stays per agent: no batch is written as such, every inbox is on its channel
    assert not [p for p in msgs if p[0] == "process"]
    for r in range(1, len(sc.agents)):
        assert sorted(m["step"] for m in msgs[("agent", str(r), "inbox")]) == list(range(60))


def test_a_step_is_one_batch_per_process_and_stream_on_the_wire(tmp_path):
    T, rid, port = 120, "perstep", free_port()
    proc = launch(EX1, tmp_path / "run", rid, "--steps", str(T), "--port", str(port),
                  "--pace", "40", "--agents-per-process", "3")  # fmt: skip
    seen: collections.Counter = collections.Counter()
    lock = threading.Lock()

    def on_sample(s) -> None:
        parts = names.parse(str(s.key_expr))[1]
        if parts[0] in ("process", "agent"):
            step = json.loads(s.payload.to_bytes())["step"]
            with lock:
                seen[(parts, step)] += 1

    session = open_client(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)), timeout=30)
    try:
        sub = session.declare_subscriber(names.name(rid, "**"), on_sample)
        served = []
        deadline = time.monotonic() + 30.0
        while not served and time.monotonic() < deadline:  # the hub serves once it is up
            replies = session.get(names.scenario_key(rid), timeout=1.0)
            served = [decode(r.ok.payload.to_bytes(), ScenarioReply) for r in replies if r.ok]
        out = finish(proc)
        sub.undeclare()
    finally:
        session.close()
    assert proc.returncode == 0, out
    groups = [[0, 1, 2], [3, 4, 5], [6]]
    # the launcher's assignment: served with the scenario, and in the record's metadata
    assert [r.processes for r in served] == [groups]
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["run"]["processes"]) == groups
    want = {("process", names.process_name(g), s): 1 for g in groups for s in ("packets", "states")}
    # every process hosts a follower (0..2 hosts agents 1 and 2): one inbox batch each
    want |= {("process", names.process_name(g), "inboxes"): 1 for g in groups}
    with lock:
        assert not [p for p, _ in seen if p[0] == "agent"], "a per-agent message on the wire"
        steps = sorted({k for _, k in seen})
        first = next(k for k in steps if all(seen[(p, k)] for p in want))
        assert first <= T // 2, f"the test's session heard complete steps only from {first}"
        for k in range(first, T):  # 3 + 3 + 3 messages a step, where 7 + 7 + 6 were
            assert {p: seen[(p, k)] for p in want} == want, k
        assert sum(n for (_, k), n in seen.items() if k == T - 1) == len(want) == 9


def test_run_without_attacks_packed_agents_matches_simulator(tmp_path):
    scenario = no_attack_scenario(tmp_path)
    sc = load_scenario(scenario).with_overrides(steps=60, seed=5)
    proc = launch(
        scenario, tmp_path / "run", "eqnone", "--steps", "60", "--seed", "5",
        "--agents-per-process", "3",
    )  # fmt: skip
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert all(m["dropped"] == 0 for m in msgs[("proxy", "step")])
    assert_same_states(states(msgs), reference(sc, tmp_path))


def test_every_packet_logged_counts_add_up_and_window_is_exact(tmp_path):
    T = 80
    sc = load_scenario(EX2).with_overrides(steps=T)
    proc = launch(EX2, tmp_path / "run", "counts", "--steps", str(T), "--agents-per-process", "4")
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    n_agents, n_edges = len(sc.agents), len(sc.edges)
    for i in range(n_agents):
        steps = [m["step"] for m in msgs[("agent", str(i), "packet")]]
        assert sorted(steps) == list(range(T)), f"agent {i}: packets missing from the log"
    records = msgs[("proxy", "step")]
    assert [m["step"] for m in records] == list(range(T))
    delivered_in_inboxes = np.zeros(T, dtype=int)
    for r in range(1, n_agents):
        for m in msgs[("agent", str(r), "inbox")]:
            delivered_in_inboxes[m["step"]] += len(m["packets"])
            assert sorted([p["sender"] for p in m["packets"]] + m["dropped"]) == [
                j for j, _ in sc.in_neighbours(r)
            ]
    for m in records:
        assert m["sent"] == n_edges == m["dropped"] + m["delivered"], m
        assert m["delivered"] == delivered_in_inboxes[m["step"]], m
    hit3 = [3 in m["attacked"] for m in records]
    assert all(hit3[20:60]), "the window [20, 60) must attack agent 3 at every step"
    # outside the window agent 3 obeys the burst bound d = 4
    run = 0
    for k in [*range(20), *range(60, T)]:
        run = run + 1 if hit3[k] else 0
        assert run <= sc.attack.max_burst, k
    # delivered packets are the senders' payloads, bit for bit
    sent = {
        (p["sender"], p["step"]): p
        for i in range(n_agents)
        for p in msgs[("agent", str(i), "packet")]
    }
    for m in msgs[("agent", "2", "inbox")]:
        for p in m["packets"]:
            assert p == sent[(p["sender"], p["step"])]
    summary = msgs[("proxy", "summary")][0]["receivers"]
    assert summary["3"]["longest_burst"] >= 40
    assert all(s["longest_burst"] <= 4 for r, s in summary.items() if r != "3")


def test_an_agent_started_separately_fetches_the_scenario_and_matches(tmp_path):
    sc = load_scenario(EX1).with_overrides(steps=50, seed=3)
    port = free_port()
    proc = launch(
        EX1, tmp_path / "run", "external", "--steps", "50", "--seed", "3", "--port", str(port),
        "--external", "3", "--agents-per-process", "6",
    )  # fmt: skip
    # as if on another host: only the endpoint and the run id, no scenario file
    agent = subprocess.run(
        cli("agent", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "external", "--id", "3"),
        cwd=ROOT, capture_output=True, timeout=90,
    )  # fmt: skip
    out = finish(proc)
    assert agent.returncode == 0, agent.stderr.decode()
    assert proc.returncode == 0, out
    assert_same_states(states(read_mcap(tmp_path / "run" / "run.mcap")), reference(sc, tmp_path))


def test_sigint_mid_run_stops_everything_and_keeps_the_log(tmp_path):
    import zenoh

    from testudo.network.session import Endpoints, open_session

    port = free_port()
    proc = launch(
        # 1000 steps at 40/s: time enough to interrupt it mid-run on a loaded machine
        EX1, tmp_path / "run", "sigint", "--steps", "1000", "--pace", "40", "--port", str(port),
        "--agents-per-process", "7",
    )  # fmt: skip
    reached = threading.Event()

    def on_step(sample: zenoh.Sample) -> None:
        if json.loads(sample.payload.to_bytes())["step"] >= 5:
            reached.set()

    from testudo.network.role import open_client

    session = open_client(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)), timeout=60)
    try:
        sub = session.declare_subscriber(names.proxy_step("sigint"), on_step)
        assert reached.wait(60), "the run never reached step 5"
        sub.undeclare()
    finally:
        session.close()
    tree = psutil.Process(proc.pid).children(recursive=True)
    assert len(tree) == 5  # router, recorder, proxy, clock, one process of 7 agents
    proc.send_signal(signal.SIGINT)
    out = finish(proc, timeout=60)
    assert proc.returncode == 130, out
    assert [p for p in tree if p.is_running() and p.status() != psutil.STATUS_ZOMBIE] == []
    assert leftovers("sigint") == []
    msgs = read_mcap(tmp_path / "run" / "run.mcap")  # the seeking reader accepts it
    done = len(msgs[("proxy", "step")])
    assert 5 <= done < 1000
    del open_session


def test_two_runs_at_once_stay_apart(tmp_path):
    runs = {"twina": 1, "twinb": 2}
    procs = {
        r: launch(EX1, tmp_path / r, r, "--steps", "40", "--seed", str(seed),
                  "--agents-per-process", "7")
        for r, seed in runs.items()
    }  # fmt: skip
    outs = {r: finish(p) for r, p in procs.items()}
    for r, seed in runs.items():
        assert procs[r].returncode == 0, outs[r]
        with open(tmp_path / r / "run.mcap", "rb") as f:
            topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
        own = topics - set(names.DERIVED_TOPICS)  # the derived ones have fixed names
        assert own and all(t.startswith(f"testudo/{r}/") for t in own), topics
        sc = load_scenario(EX1).with_overrides(steps=40, seed=seed)
        assert_same_states(states(read_mcap(tmp_path / r / "run.mcap")), reference(sc, tmp_path))


def test_a_role_that_dies_while_starting_is_one_line(tmp_path):
    """The terminal names the role, its exit status and the last line of its log."""
    env = {**os.environ, "TESTUDO_CREDENTIALS": str(tmp_path / "nowhere.cred")}
    argv = cli("run", "formation-wedge", "--steps", "20", "--no-dashboard", "--no-auth",
               "--quiet", "--out", str(tmp_path / "run"))  # fmt: skip
    proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("testudo run:")]
    assert len(lines) == 1, proc.stderr
    assert re.search(
        r"testudo run: (recorder|proxy|clock|agent/\d+) exited with status 2 while the run "
        r"started: testudo: error: TESTUDO_CREDENTIALS=.*nowhere.cred: cannot read",
        lines[0],
    ), lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout


def test_a_user_controller_in_processes_equals_the_built_in_simulation(tmp_path):
    """scenarios/paper_protocol.py, run by every agent process, against the built-in (9)."""
    user = ROOT / "scenarios" / "wedge-controller-paper.toml"
    builtin = load_scenario(ROOT / "scenarios" / "formation-wedge.toml").with_overrides(steps=40)
    proc = launch(user, tmp_path / "run", "byoc", "--steps", "40", "--agents-per-process", "2")
    out = finish(proc)
    assert proc.returncode == 0, out
    assert_same_states(
        states(read_mcap(tmp_path / "run" / "run.mcap")), reference(builtin, tmp_path)
    )
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        names_ = [a.name for a in reader.iter_attachments()]
    assert meta["controller"]["class"] == "PaperProtocol" and names_ == [
        "controller/paper_protocol.py"
    ]


def test_a_failing_controller_ends_the_run_cleanly_and_keeps_the_record(tmp_path):
    (tmp_path / "bad.py").write_text(
        "class Bad:\n    def __init__(self, ctx):\n        self.ctx = ctx\n"
        "    def control(self, obs):\n"
        "        if self.ctx.agent == 2 and obs.step == 12:\n"
        "            raise RuntimeError('boom')\n"
        "        return obs.leader_input\n"
    )
    scenario = tmp_path / "bad.toml"
    scenario.write_text(EX1.read_text() + '\n[protocol]\ncontroller = "bad.py:Bad"\n')
    proc = launch(scenario, tmp_path / "run", "byocbad", "--steps", "200")
    out = finish(proc)
    assert proc.returncode == 1, out
    line = "testudo run: agent/2 stopped: testudo: error: Bad: agent 2, step 12: control() raised"
    assert line + " RuntimeError: boom; ending the run" in out, out
    data = read_run(tmp_path / "run" / "run.mcap")
    assert 12 <= data.steps < 200  # every step done before it is on the record
    assert leftovers("byocbad") == []


def test_a_proxy_hosted_in_the_hub_matches_the_simulator_on_a_cyclic_graph(tmp_path):
    """--proxy-in-hub: formation-wedge's cycles 1 <-> 2 and 4 <-> 5, under attack,
    with auth on (the hub's own session is trusted, the agents' links are not)."""
    wedge = ROOT / "scenarios" / "formation-wedge.toml"
    sc = load_scenario(wedge).with_overrides(steps=60)
    assert {(1, 2), (2, 1)} <= {(e.sender, e.receiver) for e in sc.edges}
    argv = cli("run", str(wedge), "--out", str(tmp_path / "run"), "--run-id", "eqhub",
               "--steps", "60", "--quiet", "--no-dashboard", "--proxy-in-hub")  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _LAUNCHED.append(proc)
    roles: set[str] = set()
    deadline = time.monotonic() + 60
    # until the recorder starts: the launcher starts it last
    # (testudo.frontend.run_drive.start_roles)
    while "record" not in roles and time.monotonic() < deadline:
        with contextlib.suppress(psutil.Error):
            roles = {c.cmdline()[4] for c in psutil.Process(proc.pid).children() if c.cmdline()}
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=0.05)  # the poll period
            break  # it ended
    out = finish(proc)
    assert proc.returncode == 0, out
    assert "proxy" not in roles and {"router", "clock", "record"} <= roles, roles
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    model = AttackModel(sc)
    want = [list(model.decide(k).attacked) for k in range(60)]
    assert [m["attacked"] for m in msgs[("proxy", "step")]] == want and any(want)
    assert leftovers("eqhub") == []


def test_router_proxy_flags_are_checked_in_one_line(tmp_path):
    with pytest.raises(UsageError, match=r"--proxy: needs --run-id and --scenario"):
        router(proxy=True, run_id="x")
    wedge = ROOT / "scenarios" / "formation-wedge.toml"
    with pytest.raises(UsageError, match=r"--step-timeout: must be positive, got -1"):
        router(proxy=True, run_id="x", scenario=wedge, step_timeout=-1.0)
    with pytest.raises(UsageError, match=r"--start-step: must be at least 0, got -1"):
        router(proxy=True, run_id="x", scenario=wedge, start_step=-1)
    done = subprocess.run(cli("router", "--proxy"), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.strip().count("\n") == 0, done.stderr
    assert "--proxy: needs --run-id" in done.stderr


def test_a_client_retries_its_hub_quickly_unless_its_cfg_says_otherwise():
    """network/session.py: a client retries a lost hub every 0.1-0.5 s; --cfg wins;
    a router is left with Zenoh's own setting."""
    client = zenoh_config(Endpoints(connect=("tcp/127.0.0.1:1",)))
    assert json.loads(client.get_json("connect/retry")) == json5_retry(CLIENT_RETRY)
    cfg = (("connect/retry", "{period_init_ms: 1000}"),)
    mine = zenoh_config(Endpoints(connect=("tcp/127.0.0.1:1",), config=cfg))
    assert json.loads(mine.get_json("connect/retry"))["period_init_ms"] == 1000
    hub = zenoh_config(Endpoints(listen=("tcp/127.0.0.1:1",), mode="router"))
    assert json.loads(hub.get_json("connect/retry")) is None


def json5_retry(text: str) -> dict[str, float]:
    """CLIENT_RETRY's JSON5 object read by hand (unquoted keys), independent of Zenoh."""
    pairs = (item.split(":") for item in text.strip("{} ").split(","))
    return {k.strip(): float(v) for k, v in pairs}


def test_a_worst_case_witness_in_processes_equals_the_simulator(tmp_path):
    """The schedule `check --write-attack` writes ([[attack.schedule]]) runs through the
    proxy's one delivery rule as through the simulator's: the same states, bit for bit."""
    from_file = load_scenario(ROOT / "scenarios" / "paper-example-1-robust.toml")
    witness = Witness(8, "receiver", (((1,), (6, 7)), ((2,), (2, 3))))
    path = tmp_path / "witness.toml"
    path.write_text(witness_scenario(from_file, witness).to_toml())
    sc = load_scenario(path).with_overrides(steps=40)
    proc = launch(path, tmp_path / "run", "eqwitness", "--steps", "40")
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    attacked = [m["attacked"] for m in msgs[("proxy", "step")]]
    assert attacked[6] == [1] and attacked[2] == [2] and attacked[0] == []
    assert leftovers("eqwitness") == []
