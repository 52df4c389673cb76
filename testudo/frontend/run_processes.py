"""The processes of a `testudo run`: the run's options (Launch), which agents each agent
process hosts (assignment), each role's environment (role_env), and Run, which starts a role
(`python -P -m testudo <role> ...` in its own session, its output in DIR/logs/), puts its
lifecycle events on the record, reaps the roles that exited and stops them (SIGTERM, then
SIGKILL of the process group after a deadline).

The phases of a run that use them are in testudo/frontend/run_drive.py; testudo/frontend/launcher.py
checks the options and runs those phases.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

from testudo.frontend import hosts_run
from testudo.logformat import names
from testudo.model.messages import Event, ProxySummary, encode
from testudo.model.scenario import Scenario
from testudo.network.reconnect import HubWatch, Resend
from testudo.network.role import PARENT_ENV, POLICY_ENV, PRIORITY_ENV
from testudo.network.session import REALTIME_RUNTIME, RUNTIME_ENV

TERM_S = 5.0  # SIGTERM -> SIGKILL deadline per process
REALTIME_NICE = -10  # real time: the nice value of the roles on a step's path (root only)
# real time: their SCHED_FIFO priorities, in the order a packet needs them (root only; the
# nice value where refused). No role on the path busy-waits: each blocks with a timeout.
REALTIME_FIFO = {"router": 30, "proxy": 28, "clock": 26, "agent": 24}
SMALL_FLEET = 16  # up to this many agents, one process each by default (the most isolation)
PROCESSES_PER_CORE = 1  # a larger fleet's agent processes by default, per core


@dataclasses.dataclass(frozen=True)
class Launch:
    """The options of one `testudo run` (its flags, as testudo/frontend/commands/run.py takes
    them; the scenario file's own settings are in the scenario)."""

    scenario: Path
    out: Path | None = None
    steps: int | None = None
    seed: int | None = None
    pace: float = 0.0
    dashboard: bool = True
    agents_per_process: int | None = None  # None: chosen from the fleet and the cores
    run_id: str | None = None
    port: int | None = None
    external: tuple[int, ...] = ()
    quiet: bool = False
    restart: bool = False  # start a dead agent process again (services are always restarted)
    step_timeout: float = 2.0
    auth: bool = True  # per-run credentials and the router's access control
    acl_log: bool = False  # the router logs every ACL decision (TRACE: large; for audits)
    listen: tuple[str, ...] = ()  # extra hub endpoints for agents on other hosts
    tls_cert: Path | None = None  # the hub's certificate and key for tls/ endpoints
    tls_key: Path | None = None
    segment_mib: int = 0  # the recorder rolls to run.001.mcap, ... at this size (0: off)
    proxy_in_hub: bool = False  # the hub's process hosts the proxy (2 hops a packet, not 4)
    realtime: bool = False  # wall-clock real time (also when the file says run.mode)
    speed: float = 1.0  # real time: period dt / speed
    hosts: bool = False  # the scenario's [[hosts]] as network namespaces (root)
    hosts_subnet: str = "10.237.0.0/24"  # the one test subnet of --hosts
    tls_ca: Path | None = None  # --hosts over TLS: the CA the host routers trust


@dataclasses.dataclass
class Child:
    """A role's process started by the launcher, and how to start it again."""

    role: str
    proc: subprocess.Popen
    finite: bool  # ends by itself after the last step (agents, proxy, clock)
    reported: bool = False
    user: str | None = None  # its username on the run's router
    argv: tuple[str, ...] = ()
    restarts: int = 0
    env: dict[str, str] | None = None  # its own environment variables (the hub's RUST_LOG)


def agent_groups(sc: Scenario, per_process: int, external: tuple[int, ...]) -> list[list[int]]:
    """The agent ids of each agent process started here (the external ones excluded)."""
    ids = [i for i in sc.agent_ids if i not in external]
    return [ids[a : a + per_process] for a in range(0, len(ids), per_process)]


def default_per_process(agents: int, cores: int) -> int:
    """Agents per process when --agents-per-process is not given: one each for a small fleet
    (up to SMALL_FLEET), else PROCESSES_PER_CORE processes per core, as even as can be.

    A process puts one batch per stream and step whatever it hosts, so fewer processes mean
    fewer messages; a few per core keep every core busy (docs/performance.md)."""
    if agents <= SMALL_FLEET:
        return 1
    return math.ceil(agents / (PROCESSES_PER_CORE * max(1, cores)))


def assignment(sc: Scenario, cfg: Launch) -> list[list[int]]:
    """The agents of each agent process of the run, fixed here: the local processes, then
    each external agent in a process of its own."""
    per = cfg.agents_per_process or default_per_process(len(sc.agents), os.cpu_count() or 1)
    if cfg.hosts:  # no process spans two hosts
        return hosts_run.groups(sc, per, cfg.external)
    return [*agent_groups(sc, per, cfg.external), *([i] for i in cfg.external)]


def role_env(base: dict[str, str], role: str, *, realtime: bool) -> dict[str, str]:
    """The environment of a role the launcher starts: `base`, the launcher's pid
    (role.Lifetime), and in real time the scheduling of the roles on a step's path (nice, and
    SCHED_FIFO unless `base` sets TESTUDO_RT_PRIORITY, 0 for none) and one worker thread per
    Zenoh runtime for every role but the dashboard (unless `base` sets ZENOH_RUNTIME).

    Args:
        base: the environment before the role's own additions.
        role: the role's name ("router", "proxy", "clock", "recorder", "dashboard",
            "agent/...").
        realtime: the run is a real-time one.
    """
    out = {**base, PARENT_ENV: str(os.getpid())}
    if realtime and role not in ("dashboard", "recorder"):
        out[PRIORITY_ENV] = str(REALTIME_NICE)  # on the step's path: first served
        fifo = REALTIME_FIFO.get(role.split("/")[0], REALTIME_FIFO["agent"])
        out.setdefault(POLICY_ENV, str(fifo))
    if realtime and role != "dashboard":
        out.setdefault(RUNTIME_ENV, REALTIME_RUNTIME)
    return out


class Run:
    """One run as the launcher drives it: its options, scenario, id, folder and hub, the
    processes it started, and what it has learnt of the run so far (the step done, the
    missing senders, the proxy's summary, the agents' last states)."""

    def __init__(self, cfg: Launch, sc: Scenario, run_id: str, out: Path, hub: str) -> None:
        self.cfg, self.sc, self.run_id, self.out, self.hub = cfg, sc, run_id, out, hub
        self.children: list[Child] = []
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.events_pub = None
        self.events_out = Resend(64)  # the last events, put again after the hub's return
        self.hub_watch: HubWatch | None = None
        self.held_events: list[Event] = []
        self.creds = None  # network.security.Credentials when cfg.auth
        self.done = -1  # the last step the proxy reported
        self.missing: set[int] = set()  # senders the last proxy/step reported missing
        self.last_state: dict[int, bytes] = {}  # agent -> its last state record (--restart)
        # filled in while the run goes
        self.session = self.watch = None
        self.subs: list = []
        self.held: list = []  # the launcher's liveliness token
        self.summary: ProxySummary | None = None
        self.first_step: float | None = None
        self.last_step: float | None = None
        self.ended: float | None = None
        self.horizon: int | None = None  # the float64 precision horizon (agents/precision.py)
        self.processes = assignment(sc, cfg)  # every agent process's agents, external too
        self.local = [g for g in self.processes if not set(g) & set(cfg.external)]
        self.net = None  # network.hosts.HostNet under --hosts
        self.where: dict[str, int] = {}  # --hosts: role -> the index of its host
        self.local_hub = hub  # the launcher's and the dashboard's way to the hub
        self.stamps: queue.SimpleQueue[Event] = queue.SimpleQueue()  # from other threads

    def scenario_args(self) -> list[str]:
        """The flags that give every role the run's scenario: the resolved file, its steps and
        seed, and --realtime in real time."""
        sc = self.sc
        # the resolved file (a shipped scenario's name resolves here, once), in the run's mode
        return ["--scenario", sc.path, "--steps", str(sc.run.steps), "--seed", str(sc.run.seed),
                *(["--realtime"] if sc.run.realtime else [])]  # fmt: skip

    def start(
        self, role: str, argv: list[str], *, finite: bool, user: str | None = None,
        env: dict[str, str] | None = None, restarts: int = 0,
    ) -> Child:  # fmt: skip
        """Start a role's process (`python -m testudo` with `argv`, inside its host's namespace
        under --hosts), its output to the role's log, and publish "started" or "restarted".

        Args:
            role: the role's name ("proxy", "agent/1-2", ...), also its log's.
            argv: the role's command line after `python -m testudo`.
            finite: the role ends by itself after the last step.
            user: its username on the run's router (with --auth: its credentials' file).
            env: its own environment variables, on top of the launcher's.
            restarts: how many times it was restarted before (its log gets the suffix).
        """
        suffix = f".{restarts}" if restarts else ""
        log = open(self.logs / f"{role.replace('/', '-')}{suffix}.log", "wb")  # noqa: SIM115
        child_env = role_env({**self.env, **(env or {})}, role, realtime=self.sc.run.realtime)
        if self.creds is not None and user is not None:
            child_env.update(self.creds.env(user))  # the path of its own file, no secret
        where = self.net.exec_prefix(self.where[role]) if role in self.where else []
        proc = subprocess.Popen(
            [*where, sys.executable, "-P", "-m", "testudo", *argv],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=child_env,
            start_new_session=True,  # Ctrl-C reaches the launcher only; it stops them in order
        )
        log.close()
        child = Child(role, proc, finite, user=user, argv=tuple(argv), restarts=restarts, env=env)
        self.children.append(child)
        self.event("restarted" if restarts else "started", child, step=self.done + 1)
        return child

    def role_args(self, role: str) -> list[str]:
        """The common command line of a role: its name, the hub to connect to (the dashboard:
        the launcher's way to it), the run id and the scenario's flags."""
        hub = self.local_hub if role == "dashboard" else self.hub
        return [role, "--connect", hub, "--run-id", self.run_id, *self.scenario_args()]

    def realtime_args(self) -> list[str]:
        """The real-time speed of the proxy, the clock and the recorder (--realtime comes
        with scenario_args to every role; agents learn the period from the clock's tick)."""
        if not self.sc.run.realtime:
            return []
        return ["--speed", repr(self.cfg.speed)]

    def processes_args(self) -> list[str]:
        """The agent-to-process assignment for the roles that need it."""
        return ["--processes", names.processes_arg(self.processes)]

    def event(
        self, what: str, child: Child, *, code: int | None = None, step: int | None = None
    ) -> None:
        """Publish a lifecycle event; held back until the recorder is alive to keep it."""
        msg = Event(what, child.role, time.time(), pid=child.proc.pid, code=code, step=step)
        self.held_events.append(msg)
        if child.role in ("recorder", "router") and what in ("exited", "died") and self.watch:
            # the recorder's token may outlive it (or the hub) a moment: hold this until the
            # recorder's token is back
            self.watch.up.discard("recorder")
        self.flush_events()

    def flush_events(self) -> None:
        """Publish the held lifecycle events (with the stamps other threads queued) once the
        recorder is up to keep them; until then they stay held."""
        while not self.stamps.empty():
            self.held_events.append(self.stamps.get())
        if self.events_pub is None or self.watch is None or "recorder" not in self.watch.up:
            return
        for msg in self.held_events:
            self.events_out.put(self.events_pub, encode(msg))
        self.held_events.clear()

    def last_log_line(self, child: Child) -> str:
        """The last non-empty line of a child's log (why it died), or a pointer to the log."""
        suffix = f".{child.restarts}" if child.restarts else ""
        log = self.logs / f"{child.role.replace('/', '-')}{suffix}.log"
        try:
            lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            lines = []
        return lines[-1].strip() if lines else f"(nothing in {log})"

    def reap(self) -> list[Child]:
        """Children that exited since the last call (their 'exited' event is published)."""
        gone = []
        for c in self.children:
            if not c.reported and c.proc.poll() is not None:
                c.reported = True
                self.event("exited", c, code=c.proc.returncode)
                gone.append(c)
        return gone

    def stop(self, children: list[Child], deadline_s: float) -> None:
        """SIGTERM, then SIGKILL of the whole process group after `deadline_s`."""
        live = [c for c in children if c.proc.poll() is None]
        for c in live:
            c.proc.terminate()
        deadline = time.monotonic() + deadline_s
        for c in live:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _kill_group(c.proc)
                c.proc.wait()
        self.reap()


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
