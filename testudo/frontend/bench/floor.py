"""The messaging floor of a lockstep run: the same processes and messages, none of the work.

`testudo bench` asks how close lockstep on a graph with cycles comes to the bare 4-hop chain.
This answers what the run's own topology allows on this machine before any of testudo's
work: a hub, a proxy, a clock, a recorder, a launcher and one process per agent, each a
Zenoh client of the hub, sending per step exactly the messages of `testudo run` (every
agent process's packet batch, every follower's inbox batch once all its in-neighbours'
packets are in, one step record, every agent process's state batch; a tick every LEAD/2
steps; one agent per process, as a small fleet runs) at their sizes, but doing nothing
else: no filter, no attack, no guard, no MCAP. The recorder only stamps the step records;
the launcher only receives the states and step records. The graph is the scenario's.

With "work_us" in SPEC ({"agent": a, "proxy": p, "recorder": r}, microseconds) the roles
also burn that much CPU: an agent per step before its packet, the proxy per packet, the
recorder per message. That is the floor with a stand-in for testudo's work: how much a given
cost per step takes from the rate on this machine (docs/performance.md, "Where the cyclic
run's time goes").

Run as `python -m testudo.frontend.bench.floor ROLE SPEC` by
testudo.frontend.bench.wire.cyclic_floor (the
roles load only what a run's roles load); SPEC is a JSON object
{"connect", "listen", "run", "steps", "senders": {receiver: [senders]}, "agents", "id"}.
Each role prints "ready" once its subscribers and liveliness token are declared; the clock
allows step 0 once every role's token is up (as in a run), so no message is lost.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

from testudo.logformat import names
from testudo.network.clock import LEAD
from testudo.network.handoff import Handoff
from testudo.network.role import AliveWatch, declare_alive, open_client
from testudo.network.session import Endpoints, open_session, reliable_publisher

PACKET_B, STATE_B, STEP_B = 185, 285, 200  # sizes of the JSON batches of formation-wedge
ROLES = ("proxy", "recorder", "launcher")
READY_S = 60.0


def spin(seconds: float) -> None:
    """Burn `seconds` of this thread's CPU (a stand-in for work; 0: nothing)."""
    if seconds > 0:
        end = time.thread_time() + seconds
        while time.thread_time() < end:
            pass


def _work(spec: dict, role: str) -> float:
    return spec.get("work_us", {}).get(role, 0) / 1e6


def _step(payload: bytes) -> int:
    return int.from_bytes(payload[:4], "little")


def _msg(k: int, size: int) -> bytes:
    return k.to_bytes(4, "little") + b"x" * (size - 4)


def _relay(session, spec: dict) -> None:
    """The proxy's messages: inbox r of step k when r's senders' packets of k are in."""
    rid, steps = spec["run"], spec["steps"]
    senders = {int(r): ss for r, ss in spec["senders"].items()}
    hears = {j: [r for r, ss in senders.items() if j in ss] for j in range(spec["agents"])}
    got: Handoff[tuple[int, bytes]] = Handoff()
    session.declare_subscriber(
        names.packets(rid, "*"),
        lambda s: got.put((int(str(s.key_expr).split("/")[-2]), s.payload.to_bytes())),
    )
    pub_inbox = {r: reliable_publisher(session, names.inboxes(rid, str(r))) for r in senders}
    pub_step = reliable_publisher(session, names.proxy_step(rid))
    token = declare_alive(session, rid, "proxy")
    print("ready", flush=True)
    pending: dict[int, dict[int, bytes]] = {}
    k, work = 0, _work(spec, "proxy")
    while k < steps:
        j, p = got.get(timeout=READY_S)
        spin(work)
        have = pending.setdefault(_step(p), {})
        have[j] = p
        for r in hears[j]:
            if all(s in have for s in senders[r]):
                pub_inbox[r].put(p[:4] + b"".join(have[s] for s in senders[r]))
        while len(pending.get(k, ())) == spec["agents"]:
            del pending[k]
            pub_step.put(_msg(k, STEP_B))
            k += 1
    token.undeclare()


def _clock(session, spec: dict) -> None:
    rid, steps = spec["run"], spec["steps"]
    done: Handoff[int] = Handoff()
    session.declare_subscriber(
        names.proxy_step(rid), lambda s: done.put(_step(s.payload.to_bytes()))
    )
    pub = reliable_publisher(session, names.clock_tick(rid))
    watch = AliveWatch(session, rid)
    expected = {*ROLES, *(f"agent/{i}" for i in range(spec["agents"]))}
    if missing := watch.wait(expected, READY_S):
        raise RuntimeError(f"not alive within {READY_S:g} s: {sorted(missing)}")
    print("ready", flush=True)
    last, sent = -1, -1
    while last < steps - 1:
        allowed = min(last + LEAD, steps - 1)
        if allowed - sent >= LEAD // 2 or (allowed == steps - 1 and sent != allowed):
            pub.put(_msg(allowed, 16))
            sent = allowed
        last = max(last, done.get(timeout=READY_S))


def _sink(session, spec: dict, role: str) -> None:
    """recorder: every message of the run, the step records stamped; launcher: states, steps.
    Both end once every step record and every agent's last state is in (as the recorder)."""
    rid, steps = spec["run"], spec["steps"]
    step_key = names.proxy_step(rid)
    stamps: dict[int, int] = {}
    counts: dict[str, int] = {}  # messages by the key's last part (packets, states, tick, ...)
    cond = threading.Condition()  # Zenoh may call back from more than one thread
    work = _work(spec, role)

    def on_sample(s) -> None:
        payload, key = s.payload.to_bytes(), str(s.key_expr)
        kind = key.rsplit("/", 1)[-1]
        spin(work)
        with cond:
            counts[kind] = counts.get(kind, 0) + 1
            if key == step_key:
                stamps[_step(payload)] = time.time_ns()
            cond.notify()

    keys = [names.name(rid, "**")] if role == "recorder" else [names.states(rid, "*"), step_key]
    subs = [session.declare_subscriber(key, on_sample) for key in keys]
    token = declare_alive(session, rid, role)
    print("ready", flush=True)
    want = steps * spec["agents"]
    with cond:
        if not cond.wait_for(lambda: len(stamps) == steps and counts.get("states") == want,
                             timeout=READY_S + steps):  # fmt: skip
            raise RuntimeError(f"{role}: {len(stamps)} of {steps} steps, {counts} messages")
        got = {"stamps": stamps, "counts": counts}
    if role == "recorder":
        print(json.dumps(got), flush=True)
    token.undeclare()
    for s in subs:
        s.undeclare()


def _agent(session, spec: dict) -> None:
    rid, steps, i = spec["run"], spec["steps"], spec["id"]
    events: Handoff[tuple[str, int]] = Handoff()
    session.declare_subscriber(
        names.clock_tick(rid), lambda s: events.put(("tick", _step(s.payload.to_bytes())))
    )
    follower = str(i) in spec["senders"]
    if follower:
        session.declare_subscriber(
            names.inboxes(rid, str(i)),
            lambda s: events.put(("inbox", _step(s.payload.to_bytes()))),
        )
    pub_packet = reliable_publisher(session, names.packets(rid, str(i)))
    pub_state = reliable_publisher(session, names.states(rid, str(i)))
    token = declare_alive(session, rid, f"agent/{i}")
    print("ready", flush=True)
    allowed, boxes, work = -1, set(), _work(spec, "agent")

    def pump() -> None:
        nonlocal allowed
        kind, k = events.get(timeout=READY_S)
        if kind == "tick":
            allowed = max(allowed, k)
        else:
            boxes.add(k)

    for k in range(steps):
        while allowed < k:
            pump()
        spin(work)
        pub_packet.put(_msg(k, PACKET_B))
        if k:
            pub_state.put(_msg(k - 1, STATE_B))  # after the packet, as an agent host does
        while follower and k not in boxes:
            pump()
        boxes.discard(k)
    pub_state.put(_msg(steps - 1, STATE_B))
    token.undeclare()


def main(role: str, spec: dict) -> int:
    """One role of the bare-wire baseline, as a process (hub, agents, proxy, recorder).

    Args:
        role: the role.
        spec: its endpoints and the run's size (JSON, from the bench).

    Returns:
        The exit status.
    """
    if role == "hub":
        session = open_session(Endpoints(mode="router", listen=(spec["listen"],)))
        if spec.get("proxy_in_hub"):
            _relay(session, spec)
        else:
            print("ready", flush=True)
        sys.stdin.read()  # the parent closes stdin to stop us
        return 0
    session = open_client(Endpoints(connect=(spec["connect"],)), timeout=READY_S)
    if role in ("recorder", "launcher"):
        _sink(session, spec, role)
    else:
        {"proxy": _relay, "clock": _clock, "agent": _agent}[role](session, spec)
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1], json.loads(sys.argv[2]))
    sys.stdout.flush()
    os._exit(code)  # a Zenoh session can hang interpreter exit (platform facts)
