"""Zenoh measurements of the bench: the bare chain, the recorder's throughput, the proxy's latency.

Each starts its helper processes (testudo/frontend/bench/echo.py, `testudo router`, `testudo
record`,
`testudo proxy`) on fresh loopback ports, measures from this process, and stops them all
(close stdin / SIGTERM, SIGKILL after a deadline) whatever happens.

- bare chain: this process and one echo, direct peer-to-peer (the echo listens, we connect,
  no router). One "step" is HOPS sequential one-way hops: ping, pong, ping, pong.
- floor: testudo/frontend/bench/floor.py's roles on a hub of their own (cyclic_floor).
- recorder: COUNT state records (one agent's, steps 0 .. COUNT-1) put at full speed (reliable,
  BLOCK) through a router to `testudo record`; the rate is the count over the spread of the
  recorder's own receipt stamps (log_time in the file), and lost = COUNT - messages in the file.
  Baseline: the same stream to a bare counting subscriber (echo.py count mode) through the same
  router.
- proxy: round trips packet -> router -> `testudo proxy` -> router -> inbox (a one-follower
  scenario: the leader's and the follower's packets go out, the follower's inbox comes back),
  against packet -> router -> echo -> router over the same router; the proxy's added latency
  per hop is half the difference of the round trips (it sits on two hops of a step).
  The recorder's rate is its receipt rate; `sustained_msgs_per_s` is the count over the time
  from the first put to the recorder's exit (file finalised) less its quiet wait.
"""

from __future__ import annotations

import contextlib
import json
import queue
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from testudo.analysis.mcap_scan import log_times
from testudo.frontend.bench import floor
from testudo.frontend.bench.runs import steady_rate
from testudo.logformat import names
from testudo.model.messages import Packet, PacketBatch, State, StateBatch, encode
from testudo.model.scenario import load_scenario
from testudo.network.handoff import Handoff
from testudo.network.recorder import QUIET_S
from testudo.network.role import AliveWatch, open_client
from testudo.network.session import Endpoints, free_port, open_session, reliable_publisher

HOPS = 4  # agent -> router -> proxy -> router -> agent: see docs/performance.md
READY_S = 120.0  # a helper's start-up deadline, not a pace: generous for a loaded machine


def _payload(size: int = 160) -> bytes:
    body = b'{"step":0,"sender":1,"x_hat":[1.2345678901234567,-2.345678901234567],"u_prev":[0.5]'
    return body + b" " * max(0, size - len(body) - 1) + b"}"


@contextlib.contextmanager
def helper(argv: list[str], *, ready: str | None = None) -> Iterator[subprocess.Popen]:
    """A child process (python -P argv...), stopped on exit; waits for a `ready` stdout line."""
    proc = subprocess.Popen(
        [sys.executable, "-P", *argv],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        if ready is not None:
            wait_line(proc, ready)
        yield proc
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.close()
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def wait_line(proc: subprocess.Popen, want: str, timeout: float = READY_S) -> str:
    """The first line of `proc`'s stdout that starts with `want`.

    Args:
        proc: a process started with stdout=PIPE (bytes).
        want: the line's start.
        timeout: the most seconds to wait.

    Raises:
        RuntimeError: when the line did not come in time (the lines seen are in the message).
    """
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if not r:
            break
        line = proc.stdout.readline().decode(errors="replace")
        if not line:
            break
        seen.append(line)
        if line.startswith(want):
            return line
    raise RuntimeError(
        f"{proc.args[2:4]} not {want!r} within {timeout:g} s: {''.join(seen)[-500:]}"
    )


def _echo(spec: dict) -> list[str]:
    return ["-m", "testudo.frontend.bench.echo", json.dumps(spec)]


def _session(**kw):
    return open_session(Endpoints(**kw))


def _roundtrips(session, puts: list[tuple[str, bytes]], in_key: str, n: int) -> np.ndarray:
    """n round trips: every (key, payload) of `puts` is put, then one sample on in_key awaited.

    '"step":0' in a payload becomes the round trip's number (the proxy wants step order).
    """
    got: Handoff[bytes] = Handoff()
    sub = session.declare_subscriber(in_key, lambda s: got.put(b""))
    pubs = {key: reliable_publisher(session, key) for key, _ in puts}
    times = np.empty(n)
    try:
        for i in range(n):
            msgs = [(pubs[key], m.replace(b'"step":0', b'"step":%d' % i)) for key, m in puts]
            t = time.perf_counter()
            for pub, m in msgs:
                pub.put(m)
            try:
                got.get(timeout=10.0)
            except queue.Empty:
                raise RuntimeError(f"no answer on {in_key} to round trip {i}") from None
            times[i] = time.perf_counter() - t
    finally:
        sub.undeclare()
        for p in pubs.values():
            p.undeclare()
    return times


def _warm(session, out_key: str, in_key: str) -> None:
    """Until the other end answers (its subscriber may not be matched yet), at most READY_S."""
    got: Handoff[bytes] = Handoff()
    sub = session.declare_subscriber(in_key, lambda s: got.put(b""))
    pub = reliable_publisher(session, out_key)
    deadline = time.monotonic() + READY_S
    try:
        while True:
            pub.put(_payload())
            try:
                got.get(timeout=0.05)
                break
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise RuntimeError("the echo never answered") from None
        time.sleep(0.1)  # let stray answers of the warm-up land before measuring
        while not got.empty():
            got.get_nowait()
    finally:
        sub.undeclare()
        pub.undeclare()


def bare_chain(steps: int) -> dict:
    """Steps/s of a direct peer-to-peer chain making HOPS sequential hops per step."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    spec = {"mode": "echo", "session": {"mode": "peer", "listen": [ep]},
            "sub": "bench/ping", "pub": "bench/pong"}  # fmt: skip
    with helper(_echo(spec), ready="ready"):
        s = _session(mode="peer", connect=(ep,))
        try:
            _warm(s, "bench/ping", "bench/pong")
            rtt = _roundtrips(s, [("bench/ping", _payload())], "bench/pong", steps * HOPS // 2)
        finally:
            s.close()
    per_step = rtt.reshape(steps, HOPS // 2).sum(axis=1)
    return {
        "steps": steps,
        "hops_per_step": HOPS,
        "steps_per_s": steps / float(per_step.sum()),
        "hop_us_p50": float(np.median(rtt)) / 2 * 1e6,
    }


def _router(port: int):
    return helper(["-m", "testudo", "router", "--listen", f"tcp/127.0.0.1:{port}"])


def _client(port: int):
    return open_client(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)), timeout=READY_S)


def _states(count: int) -> list[bytes]:
    """Agent 1's state records of steps 0 .. count-1, as a run of the fleet (n = 4) puts them:
    each the state batch of its process of one agent."""
    x = [1.2345678901234567, -2.345678901234567, 0.12345678901234567, -0.2345678901234567]
    return [
        encode(StateBatch(k, [State(step=k, agent=1, x=x, z=x, x_hat=x, u=[0.5])]))
        for k in range(count)
    ]


def _blast(session, key: str, payloads: list[bytes]) -> float:
    pub = reliable_publisher(session, key)
    t = time.perf_counter()
    for payload in payloads:
        pub.put(payload)
    dt = time.perf_counter() - t
    pub.undeclare()
    return dt


def recorder_throughput(count: int, scenario: Path, workdir: Path) -> dict:
    """Messages/s into run.mcap and the number lost, with a bare subscriber as baseline."""
    rid = "benchrec"
    key = names.states(rid, "1")  # the wire's key; the file's channel is agent 1's state
    # a run's states: each step's record once (the Foxglove derivation decodes only the steps
    # it chooses; a stream of one step repeated would be decoded, and refused, every time)
    payloads = _states(count)
    port = free_port()
    out = {"count": count}
    with _router(port):
        s = _client(port)
        try:
            spec = {"mode": "count", "session": {"connect": [f"tcp/127.0.0.1:{port}"]},
                    "sub": key, "count": count, "timeout": 120}  # fmt: skip
            with helper(_echo(spec), ready="ready") as counter:
                _warm_sub(s, key)
                pub_s = _blast(s, key, payloads)
                res = json.loads(wait_line(counter, "{", timeout=120))
            out["bare_received"] = res["received"]
            out["bare_msgs_per_s"] = res["received"] / max(res["span_s"], 1e-9)
            out["bare_publish_s"] = pub_s
            mcap = workdir / "recorder-bench.mcap"
            mcap.unlink(missing_ok=True)
            argv = ["-m", "testudo", "record", "--connect", f"tcp/127.0.0.1:{port}",
                    "--run-id", rid, "--scenario", str(scenario), "--out", str(mcap)]  # fmt: skip
            with helper(argv) as rec:
                _wait_alive(s, rid, "recorder")
                t0 = time.perf_counter()
                out["recorder_publish_s"] = _blast(s, key, payloads)
                rec.terminate()  # it drains what it has, then finalises the file
                rec.wait(timeout=60)
                out["recorder_drained_s"] = time.perf_counter() - t0
        finally:
            s.close()
    stamps = log_times(mcap, names.state(rid, 1))
    recorded = len(stamps)
    span = (max(stamps) - min(stamps)) / 1e9 if recorded > 1 else float("nan")
    out["recorded"] = recorded
    out["lost"] = count - recorded
    out["recorder_msgs_per_s"] = recorded / span
    # publish start -> the recorder exited, less its quiet wait (QUIET_S): all was written
    out["sustained_msgs_per_s"] = recorded / max(out["recorder_drained_s"] - QUIET_S, 1e-9)
    return out


def _warm_sub(session, key: str) -> None:
    """Wait until a subscriber other than ours matches `key` (the counter's)."""
    pub = session.declare_publisher(key)
    deadline = time.monotonic() + READY_S
    try:
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no subscriber on {key}")
            time.sleep(0.02)  # polling a status with a deadline
    finally:
        pub.undeclare()


def _wait_alive(session, rid: str, role: str) -> None:
    watch = AliveWatch(session, rid)
    try:
        if watch.wait({role}, READY_S):
            raise RuntimeError(f"{role} not alive within {READY_S:g} s")
    finally:
        watch.undeclare()


def proxy_latency(samples: int, scenario: Path) -> dict:
    """Round trips through `testudo proxy` and through a bare echo on the same router (us)."""
    rid = "benchproxy"
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"

    dyn = load_scenario(scenario).dynamics

    def packet(i: int) -> bytes:  # the proxy's guard wants the scenario's dimensions
        p = Packet(step=0, sender=i, x_hat=np.linspace(-1.25, 1.5, dyn.n).tolist(),
                   u_prev=np.linspace(0.5, 0.75, dyn.m).tolist())  # fmt: skip
        return encode(PacketBatch(0, [p]))

    with _router(port):
        s = _client(port)
        try:
            # the same two puts each way; the echo answers the second, as the proxy does
            puts = [(names.packets(rid, str(i)), packet(i)) for i in (0, 1)]
            spec = {"mode": "echo", "session": {"connect": [hub]},
                    "sub": names.packets(rid, "1"), "pub": names.inboxes(rid, "1")}  # fmt: skip
            with helper(_echo(spec), ready="ready"):
                _warm(s, names.packets(rid, "1"), names.inboxes(rid, "1"))
                direct = _roundtrips(s, puts, names.inboxes(rid, "1"), samples)
            argv = ["-m", "testudo", "proxy", "--connect", hub, "--run-id", rid,
                    "--scenario", str(scenario), "--steps", str(samples)]  # fmt: skip
            with helper(argv):
                _wait_alive(s, rid, "proxy")
                via = _roundtrips(s, puts, names.inboxes(rid, "1"), samples)
        finally:
            s.close()
    d50, d99 = (float(v) for v in np.percentile(direct, [50, 99]) * 1e6)
    p50, p99 = (float(v) for v in np.percentile(via, [50, 99]) * 1e6)
    return {
        "samples": samples,
        "direct_rtt_us_p50": d50,
        "direct_rtt_us_p99": d99,
        "proxy_rtt_us_p50": p50,
        "proxy_rtt_us_p99": p99,
        # the proxy is on 2 of a step's hops: its share of one hop is half the extra round trip
        "added_us_p50": (p50 - d50) / 2,
        "added_us_p99": (p99 - d99) / 2,
        "direct_hop_us_p50": d50 / 2,
    }


def cyclic_floor(
    scenario: Path, steps: int, *, proxy_in_hub: bool = False, work_us: dict | None = None
) -> dict:
    """Steps/s of the messaging floor of `scenario`'s graph (testudo/frontend/bench/floor.py): its
    processes and every message of a run's step, none of the work; and the messages counted.
    `work_us`: CPU to burn in place of the work, in microseconds ({"agent": per step,
    "proxy": per packet, "recorder": per message}; floor.py)."""
    sc = load_scenario(scenario)
    port = free_port()
    spec = {"run": f"floor{port}", "steps": steps, "agents": len(sc.agents),
            "listen": f"tcp/127.0.0.1:{port}", "connect": f"tcp/127.0.0.1:{port}",
            "senders": {str(r): [j for j, _ in sc.in_neighbours(r)] for r in sc.agent_ids[1:]},
            "proxy_in_hub": proxy_in_hub, "work_us": dict(work_us or {})}  # fmt: skip

    def argv(role: str, **more) -> list[str]:
        return ["-m", "testudo.frontend.bench.floor", role, json.dumps({**spec, **more})]

    roles = [r for r in floor.ROLES if r != "proxy" or not proxy_in_hub]
    with contextlib.ExitStack() as stack:
        stack.enter_context(helper(argv("hub"), ready="ready"))
        procs = {r: stack.enter_context(helper(argv(r))) for r in roles}
        for i in sc.agent_ids:
            procs[f"agent/{i}"] = stack.enter_context(helper(argv("agent", id=i)))
        stack.enter_context(helper(argv("clock"), ready="ready"))
        line = wait_line(procs["recorder"], "{", timeout=floor.READY_S + steps)
    got = json.loads(line)
    rate = steady_rate({int(k): t for k, t in got["stamps"].items()})
    return {"steps": steps, "processes": len(procs) + 2, "steps_per_s": rate,
            "proxy_in_hub": proxy_in_hub, "work_us": spec["work_us"],
            "messages": got["counts"]}  # fmt: skip
