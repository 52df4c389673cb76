"""What every runtime process (agent, proxy, clock, recorder, router) shares.

- :class:`Lifetime`: a stop flag set by SIGTERM / SIGINT, and the parent watch: a process
  started by the launcher exits when the launcher dies (even by kill -9). The kernel sends it
  SIGTERM then (prctl's PR_SET_PDEATHSIG), and its parent pid changes when it is re-parented.
  The launcher names itself in PARENT_ENV: a child still importing when the launcher was
  killed would otherwise take its new parent for the launcher, and never notice.
- the scenario, either from a file or fetched from the run's queryable (names.scenario_key),
  so that a process started by hand on another host needs only `--connect` and `--run-id`
  (the source of a [protocol] controller file travels in the same reply);
- liveliness: a token per role, declared after the role's subscribers, and a wait for a set
  of roles.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from testudo.logformat import names
from testudo.model.errors import EndpointError
from testudo.model.messages import ScenarioReply, decode, encode
from testudo.model.scenario import Scenario, load_scenario, parse_scenario
from testudo.network.session import Endpoints, open_session

PRIORITY_ENV = "TESTUDO_NICE"  # real time: the launcher asks its roles for this nice value
POLICY_ENV = "TESTUDO_RT_PRIORITY"  # real time: ... and for this SCHED_FIFO priority (1-99)
REALTIME_SWITCH_S = 200e-6  # real time: the GIL's hand-over interval (CPython's is 5 ms)
PARENT_ENV = "TESTUDO_PARENT_PID"  # the launcher's pid, in the environment of each of its roles
PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent's thread exits


def _threads() -> list[int]:
    """This process's threads (imports start some); new ones inherit from their creator."""
    return [int(t) for t in os.listdir("/proc/self/task")] or [0]


def take_priority(environ=os.environ) -> str | None:
    """Real time: this process's scheduling as the launcher asks for a real-time run's roles
    on a step's path: SCHED_FIFO at the priority in POLICY_ENV (the hub above the proxy above
    the clock and the agents), else the nice value in PRIORITY_ENV; and the GIL handed over
    every REALTIME_SWITCH_S. Call it before opening a
    session: Zenoh's threads inherit it. A loaded machine then delays the run's steps less
    (a tick's wake-up, a packet's hops). Returns the one line to log when the system refuses
    (not root, a container's limits): the run goes on at the next best or the normal policy."""
    lines = []
    if environ.get(PRIORITY_ENV) or environ.get(POLICY_ENV):
        # a Zenoh callback waits for the GIL at most this long, not CPython's 5 ms
        sys.setswitchinterval(REALTIME_SWITCH_S)
    fifo = environ.get(POLICY_ENV)
    if fifo and fifo != "0":  # 0: not asked for
        try:
            param = os.sched_param(int(fifo))
            for tid in _threads():
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            return None
        except (OSError, ValueError) as exc:
            lines.append(f"SCHED_FIFO {fifo} refused: {exc}")
    want = environ.get(PRIORITY_ENV)
    if want:
        try:
            nice = int(want)
            for tid in _threads():
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except (OSError, ValueError) as exc:
            lines.append(f"nice {want} refused: {exc}")
    if not lines:
        return None
    return f"real time: kept the normal priority ({'; '.join(lines)})"


class Lifetime:
    """Stop flag (SIGTERM, SIGINT, or the parent's death) for a role's main loop.

    Args:
        watch_parent: stop when the parent (PARENT_ENV's pid, else the parent at this call)
            is gone. The variable is taken out of the environment: this process's own
            children have another parent.
    """

    def __init__(self, *, watch_parent: bool = True) -> None:
        self.stop = threading.Event()
        self._signalled = False
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._on_signal)
        named = os.environ.pop(PARENT_ENV, None)
        self._ppid = None
        if watch_parent:
            self._ppid = int(named) if named and named.isdigit() else os.getppid()
            _death_signal(signal.SIGTERM)
        if self._ppid is not None and os.getppid() != self._ppid:
            self.stop.set()  # the parent died before the signal was asked for

    def _on_signal(self, signum: int, frame: object) -> None:
        # once only: a kill -9 of the launcher brought several SIGTERMs in a row, and a handler
        # run inside the first one's stop.set() waited for ever on that Event's own lock
        if self._signalled:
            return
        self._signalled = True
        self.stop.set()

    def done(self) -> bool:
        """True once the process should wind down."""
        if self._ppid is not None and os.getppid() != self._ppid:
            self.stop.set()  # re-parented: the launcher is gone
        return self.stop.is_set()


def _death_signal(sig: int) -> None:
    """Ask the kernel for `sig` when the parent dies (Linux; elsewhere the poll of done())."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)


def open_client(ep: Endpoints, *, timeout: float = 20.0, life: Lifetime | None = None):
    """Open a session, retrying while the hub is not up yet (processes start in any order)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(ep)
        except EndpointError:
            if time.monotonic() > deadline or (life is not None and life.done()):
                raise
            time.sleep(0.1)  # retry backoff, not synchronisation


# --- the scenario ----------------------------------------------------------------------------


def scenario_reply(sc: Scenario, processes: list[list[int]] | None = None) -> bytes:
    """What the scenario queryable answers: the TOML text and the run's overrides, and the
    agents of each agent process (the launcher's assignment)."""
    spec = sc.controller
    source = spec.source if spec is not None and spec.is_file else None
    attackers = {p.spec.ref: p.spec.source for p in sc.attack.plugin if p.spec.is_file} or None
    return encode(ScenarioReply(sc.text, sc.path, sc.run.steps, sc.run.seed, source, processes,
                                sc.run.realtime, attackers))  # fmt: skip


def scenario_from_reply(payload: bytes) -> Scenario:
    """The served scenario; its controller file's code comes with it (the file need not
    exist on this host). A module controller ("pkg.mod:Class") must be importable here."""
    reply = decode(payload, ScenarioReply)
    sc = parse_scenario(reply.toml, reply.path, controller_source=reply.controller_source,
                        realtime=reply.realtime,
                        attacker_sources=reply.attacker_sources)  # fmt: skip
    return sc.with_overrides(steps=reply.steps, seed=reply.seed)


def serve_scenario(
    session: zenoh.Session, run_id: str, sc: Scenario, *, processes: list[list[int]] | None = None
) -> zenoh.Queryable:
    """Answer the run's scenario queries (names.scenario_key) with the scenario.

    Args:
        session: the serving Zenoh session.
        run_id: the run's id.
        sc: the scenario.
        processes: the agents each agent process hosts (the launcher's packing), if any.

    Returns:
        The queryable; undeclare it to stop serving.
    """
    reply = scenario_reply(sc, processes)
    key = names.scenario_key(run_id)

    def on_query(query: zenoh.Query) -> None:
        query.reply(key, reply)

    return session.declare_queryable(key, on_query)


def fetch_scenario(
    session: zenoh.Session, run_id: str, *, timeout: float = 20.0, life: Lifetime | None = None
) -> Scenario:
    """The scenario of run `run_id` from the network, retrying until `timeout`."""
    deadline = time.monotonic() + timeout
    key = names.scenario_key(run_id)
    while time.monotonic() < deadline and not (life is not None and life.done()):
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None:
                return scenario_from_reply(reply.ok.payload.to_bytes())
        time.sleep(0.1)  # nobody serves it yet: retry backoff
    raise EndpointError(
        f"run {run_id}: no scenario served on {key} within {timeout:g} s (pass --scenario FILE)"
    )


def resolve_scenario(
    session: zenoh.Session,
    run_id: str,
    path: Path | None,
    *,
    steps: int | None,
    seed: int | None,
    life: Lifetime | None = None,
    realtime: bool = False,
) -> Scenario:
    """A role's scenario: from its file when given, else fetched from the run (its mode with it).

    Args:
        session: the role's Zenoh session.
        run_id: the run's id.
        path: the scenario file, or None to fetch it from the run (names.scenario_key).
        steps: the run's steps, when they override the file's.
        seed: the run's seed, when it overrides the file's.
        life: stops the fetch when the role is stopped.
        realtime: the file in real-time mode, as `run --realtime` gave it.
    """
    if path is not None:
        return load_scenario(path, realtime=realtime).with_overrides(steps=steps, seed=seed)
    return fetch_scenario(session, run_id, life=life).with_overrides(steps=steps, seed=seed)


# --- liveliness ------------------------------------------------------------------------------


LINGER_S = 5.0  # a finished role waits at most this long for it before closing its session


def linger_for_the_record(session: zenoh.Session, run_id: str, life: Lifetime | None) -> None:
    """Before a finished role closes its session: wait until the run's recorder has the last
    step (names.RECORD_COMPLETE), at most LINGER_S; at once when no recorder is up. A session
    closed while the hub pushes back drops what it still queues (seen under load: an N = 200
    run's last two proxy/step records), and the record must hold every message."""
    watch = AliveWatch(session, run_id)
    try:
        if not watch.wait({"recorder"}, 0.5, life):
            watch.wait({names.RECORD_COMPLETE}, LINGER_S, life)
    finally:
        watch.undeclare()


def declare_alive(session: zenoh.Session, run_id: str, role: str) -> zenoh.LivelinessToken:
    """Declare AFTER the role's subscribers: a peer that sees the token may publish to it."""
    return session.liveliness().declare_token(names.alive(run_id, role))


class AliveWatch:
    """The set of roles of a run whose liveliness tokens are up right now."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self._prefix = names.alive(run_id, "")
        self._cond = threading.Condition()
        self.up: set[str] = set()
        self.ever: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(
            names.alive(run_id, "**"), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr)[len(self._prefix) :]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.up.add(role)
                self.ever.add(role)
            else:
                self.up.discard(role)
            self._cond.notify_all()

    def wait(self, roles: set[str], timeout: float, life: Lifetime | None = None) -> set[str]:
        """Wait until every role in `roles` is up; returns the missing ones (empty = all up)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not roles <= self.up:
                left = deadline - time.monotonic()
                if left <= 0 or (life is not None and life.done()):
                    break
                self._cond.wait(min(left, 0.2))
            return roles - self.up

    def undeclare(self) -> None:
        """Stop watching."""
        self._sub.undeclare()
