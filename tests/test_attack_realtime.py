"""`testudo attack` in real time: --stall I --ms T and the latency models' --model switches land
on names.attack_control as the messages the wire applies; bad input is one line, exit 2.

The run is a stand-in: a session that serves the scenario, holds the proxy's and the agents'
liveliness tokens and subscribes to the attack key, as the proxy and the agent processes do.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading

import pytest
from test_dashboard_timing import LATENCY_AND_STALL, wedge_text

from testudo.frontend.cli import main
from testudo.frontend.commands.attack import attack
from testudo.frontend.errors import UsageError
from testudo.logformat import names
from testudo.model.errors import EndpointError
from testudo.model.messages import AgentStep, encode
from testudo.model.scenario import load_scenario, parse_scenario
from testudo.network.role import serve_scenario
from testudo.network.session import Endpoints, free_port, open_session, reliable_publisher

pytestmark = pytest.mark.zenoh
REALTIME = parse_scenario(wedge_text(LATENCY_AND_STALL, dt=0.02), "wedge-rt.toml")


@contextlib.contextmanager
def stand_in(sc, rid: str, *, agents=range(7), timings: bool = False):
    """A router and a run's stand-in on it: yields (endpoint, the commands received). With
    `timings`, agent 1 puts an AgentStep every 20 ms, as in a real-time run."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(Endpoints(listen=(ep,), mode="router"))
    run = open_session(Endpoints(connect=(ep,)))
    got: queue.Queue = queue.Queue()
    sub = run.declare_subscriber(
        names.attack_control(rid), lambda s: got.put(json.loads(s.payload.to_bytes()))
    )
    served = serve_scenario(run, rid, sc)
    roles = ["proxy", *(f"agent/{i}" for i in agents)]
    tokens = [run.liveliness().declare_token(names.alive(rid, r)) for r in roles]
    stop = threading.Event()
    ticker = threading.Thread(target=_tick, args=(run, rid, stop))
    if timings:
        ticker.start()
    try:
        yield ep, got
    finally:
        stop.set()
        if timings:
            ticker.join()
        for t in tokens:
            t.undeclare()
        served.undeclare()
        sub.undeclare()
        run.close()
        hub.close()


def _tick(session, rid: str, stop: threading.Event) -> None:
    pub = reliable_publisher(session, names.agent_step(rid, 1))
    k = 0
    while not stop.wait(0.02):  # the stand-in's period, not a synchronisation
        pub.put(encode(AgentStep(k, 1, k * 20_000_000, "monotonic", begin_ns=k * 20_000_000)))
        k += 1
    pub.undeclare()


def test_stall_lands_on_the_attack_key(capsys) -> None:
    with stand_in(REALTIME, "st") as (ep, got):
        assert attack(connect=(ep,), run_id="st", stall=2, ms=500.0) == 0
        assert got.get(timeout=10.0) == {"op": "stall", "agent": 2, "ms": 500.0}
        assert main(["attack", "--connect", ep, "--run-id", "st", "--stall", "0", "--ms",
                     "250"]) == 0  # fmt: skip
        assert got.get(timeout=10.0) == {"op": "stall", "agent": 0, "ms": 250.0}
    out = capsys.readouterr().out.splitlines()
    assert [json.loads(line) for line in out] == [
        {"op": "stall", "agent": 2, "ms": 500.0},
        {"op": "stall", "agent": 0, "ms": 250.0},
    ]


def test_latency_models_switch_and_tune_by_name(capsys) -> None:
    with stand_in(REALTIME, "lat") as (ep, got):
        attack(connect=(ep,), run_id="lat", model="latency[0]", off=True)
        attack(connect=(ep,), run_id="lat", model="latency[0]", set=("ms=40",))
        assert got.get(timeout=10.0) == {"op": "model", "model": "latency[0]", "on": False}
        assert got.get(timeout=10.0) == {
            "op": "tune",
            "model": "latency[0]",
            "values": {"ms": 40.0},
        }
    capsys.readouterr()


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        ({"stall": 2}, r"^attack: --stall I needs --ms T"),
        ({"ms": 5.0}, r"^attack: --ms goes with --stall I or --partition HOST$"),
        ({"stall": 2, "ms": 0.0}, r"^attack: --ms: ms must be > 0 and at most 1e\+09, got 0$"),
        ({"stall": 2, "ms": -3.0}, r"^attack: --ms: ms must be > 0 .*, got -3$"),
        ({"stall": 2, "ms": float("inf")}, r"^attack: --ms: ms must be > 0 .*, got inf$"),
        ({"stall": -1, "ms": 5.0}, r"^attack: --stall: -1 is not an agent id"),
        ({"stall": 2, "ms": 5.0, "force": 1}, r"exactly one of .*--model, --stall$"),
    ],
)
def test_bad_stall_flags_are_refused_before_connecting(flags, match) -> None:
    with pytest.raises(UsageError, match=match):
        attack(connect=("tcp/127.0.0.1:1",), run_id="x", **flags)


def test_a_stall_needs_an_agent_of_a_real_time_run(capsys) -> None:
    with stand_in(REALTIME, "who", agents=range(5)) as (ep, got):
        with pytest.raises(UsageError, match=r"^attack: --stall: 7 is not an agent id \(0\.\.6\) "
                           "in run who$"):  # fmt: skip
            attack(connect=(ep,), run_id="who", stall=7, ms=100.0)
        with pytest.raises(EndpointError, match=r"^attack: --stall: agent 6 of run who is not up"):
            attack(connect=(ep,), run_id="who", stall=6, ms=100.0, wait=0.5)
        assert got.empty()  # the refusals come before the put
    with stand_in(load_scenario("formation-wedge"), "lock") as (ep, got):
        lockstep = (r"^attack: --stall: run lock is a lockstep run \(.*formation-wedge.toml: "
                    r"run.mode = \"lockstep\", and no agent step timing came in 2 s\); a stall "
                    "needs a real-time run")  # fmt: skip
        with pytest.raises(UsageError, match=lockstep):
            attack(connect=(ep,), run_id="lock", stall=2, ms=100.0)
        assert main(["attack", "--connect", ep, "--run-id", "lock", "--stall", "2", "--ms",
                     "100"]) == 2  # fmt: skip
        assert got.empty()
    with stand_in(load_scenario("formation-wedge"), "rtl", timings=True) as (ep, got):
        # `run --realtime` of the lockstep file: its step timings come, the stall goes out
        assert attack(connect=(ep,), run_id="rtl", stall=3, ms=100.0) == 0
        assert got.get(timeout=10.0) == {"op": "stall", "agent": 3, "ms": 100.0}
    err = capsys.readouterr().err.strip()
    assert err.startswith("testudo: error: attack: --stall: run lock is a lockstep run") and (
        "\n" not in err
    )
