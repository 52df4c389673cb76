"""`testudo run`: one run as separate OS processes on one machine, then a summary.

Order: the hub (a router-mode session on a free loopback port, also serving the scenario), then
at once, without waiting for the hub to listen, the recorder, the proxy (unless the hub hosts
it: --proxy-in-hub), the clock and the agent processes, all as `python -P -m testudo <role>
--connect tcp/127.0.0.1:PORT --run-id R ...`, each in its own session (process group) with its
output in DIR/logs/. The launcher fixes which agents each agent process hosts (`assignment`:
--agents-per-process, or by default one process per agent for a fleet of up to SMALL_FLEET,
else PROCESSES_PER_CORE per core, and it says so), gives each process its own credentials, and
passes the assignment to the hub (it serves it with the scenario), the proxy and the recorder
(into run.mcap's metadata). `-P` keeps the working directory off sys.path: a user's own
`agents/` or `network/` folder cannot shadow testudo's modules. A role that dies while the run
starts ends the run with one line: the role, its exit status and the last line of its log; so does
an agent or the proxy that stops with a testudo error later (a failing [protocol] controller or
[[attack.plugin]] attacker: exit status 2), and the record keeps every step done. The clock allows
step 0 once every role is alive. The run ends by itself when the proxy, the clock and the agents
have exited; then the recorder finalises DIR/run.mcap and the hub goes. A hub that dies (kill -9)
is started again on the same endpoint, with the same credentials, at most HUB_RESTARTS times: the
clients reconnect by themselves and put again what the outage may have lost (network/reconnect.py),
so the run goes on as if nothing happened. Ctrl-C / SIGTERM take the same way down (terminate, kill
after a deadline) and keep what was recorded. Every child also exits when the launcher dies (it
watches its parent pid), so kill -9 leaves nothing behind.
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
import threading
import time
from pathlib import Path

from rich.progress import Progress

from testudo.agents.detector import ResidualModel
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.plugin_attack import proxy_problem
from testudo.agents.precision import precision_horizon
from testudo.frontend import hosts_run
from testudo.frontend.errors import UsageError
from testudo.frontend.realtime_summary import resolution_warning, summary_line
from testudo.frontend.run_summary import counts_from_record, counts_from_tally
from testudo.logformat import names
from testudo.logformat.mcap_log import next_segment
from testudo.model.errors import EndpointError, MessageError, RunFileError
from testudo.model.messages import (
    Event,
    ProxyStep,
    ProxySummary,
    State,
    StateBatch,
    decode,
    encode,
    json_text,
    split,
)
from testudo.model.scenario import Scenario, load_scenario
from testudo.network import security
from testudo.network.handoff import Handoff
from testudo.network.reconnect import HubWatch, Resend
from testudo.network.role import (
    PARENT_ENV,
    POLICY_ENV,
    PRIORITY_ENV,
    AliveWatch,
    Lifetime,
    declare_alive,
)
from testudo.network.session import (
    REALTIME_RUNTIME,
    RUNTIME_ENV,
    Endpoints,
    free_port,
    open_session,
    reliable_publisher,
)

TERM_S = 5.0  # SIGTERM -> SIGKILL deadline per process
RECORDER_S = 15.0  # the recorder may need to drain
STARTUP_S = 60.0  # every local role alive by then
HOUSEKEEP_S = 0.05  # children polled, events flushed at most this often
HUB_RESTARTS = 5  # a hub that dies more often ends the run
REALTIME_NICE = -10  # real time: the nice value of the roles on a step's path (root only)
# real time: their SCHED_FIFO priorities, in the order a packet needs them (root only; the
# nice value where refused). No role on the path busy-waits: each blocks with a timeout.
REALTIME_FIFO = {"router": 30, "proxy": 28, "clock": 26, "agent": 24}
LATE_WARN = 0.10  # real time: run warns once when the late rate passes this
SMALL_FLEET = 16  # up to this many agents, one process each by default (the most isolation)
PROCESSES_PER_CORE = 1  # a larger fleet's agent processes by default, per core


@dataclasses.dataclass(frozen=True)
class Launch:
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


def _check(cfg: Launch, sc: Scenario) -> None:
    if cfg.agents_per_process is not None and cfg.agents_per_process < 1:
        raise UsageError(f"--agents-per-process: must be at least 1, got {cfg.agents_per_process}")
    if cfg.pace < 0:
        raise UsageError(f"--pace: {cfg.pace} is negative")
    bad = [i for i in cfg.external if i not in sc.agent_ids]
    if bad:
        raise UsageError(f"--external: {bad} are not agent ids of {sc.name}")
    if not cfg.speed > 0:
        raise UsageError(f"--speed: must be positive, got {cfg.speed:g}")
    why = proxy_problem(sc, realtime=cfg.realtime)
    if why is not None:
        raise UsageError(why)
    if not (cfg.realtime or sc.run.realtime):
        if cfg.speed != 1.0:
            raise UsageError('--speed: only in real time (--realtime or run.mode = "realtime")')
        return
    for flag, on in (("--pace", cfg.pace > 0), ("--restart", cfg.restart)):
        if on:
            raise UsageError(f"{flag}: not in a real-time run (the period is the pace, and a "
                             "real-time agent does not rejoin)")  # fmt: skip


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


class _Run:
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
        sc = self.sc
        # the resolved file (a shipped scenario's name resolves here, once), in the run's mode
        return ["--scenario", sc.path, "--steps", str(sc.run.steps), "--seed", str(sc.run.seed),
                *(["--realtime"] if sc.run.realtime else [])]  # fmt: skip

    def start(
        self, role: str, argv: list[str], *, finite: bool, user: str | None = None,
        env: dict[str, str] | None = None, restarts: int = 0,
    ) -> Child:  # fmt: skip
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


def _start_dashboard(run: _Run) -> None:
    """Start `testudo dashboard` and print its URL line once it serves."""
    run.start("dashboard", run.role_args("dashboard"), finite=False, user="dashboard")
    log = run.logs / "dashboard.log"

    def announce() -> None:  # the URL is in the child's log; never hold up the run for it
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            for line in log.read_text(errors="replace").splitlines():
                if line.startswith("dashboard: http"):
                    print(hosts_run.dashboard_line(run, line) if run.net else line, flush=True)
                    return
            time.sleep(0.2)

    threading.Thread(target=announce, name="dashboard-url", daemon=True).start()


def launch(cfg: Launch) -> int:
    """Run `cfg` to the end (or to Ctrl-C); returns the exit status."""
    # --realtime is the file's mode, applied before the file is validated
    sc = load_scenario(cfg.scenario, realtime=cfg.realtime)
    sc = sc.with_overrides(steps=cfg.steps, seed=cfg.seed)
    _check(cfg, sc)
    if sc.detector.kind != "none":  # a detector testudo cannot build: one line, no process
        ResidualModel.of(sc)
    run_id = cfg.run_id or names.new_run_id()
    out = cfg.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{run_id}"
    out.mkdir(parents=True, exist_ok=True)
    if (out / "run.mcap").exists():
        raise UsageError(f"--out: {out / 'run.mcap'} exists already; choose another folder")
    hub = f"tcp/127.0.0.1:{cfg.port or free_port()}"
    run = _Run(cfg, sc, run_id, out, hub)
    if cfg.hosts:
        run.net = hosts_run.open_network(sc, run_id, cfg.hosts_subnet)
        run.where = hosts_run.placement(sc, run.processes)
        run.local_hub = f"unixsock-stream/{hosts_run.socket_path(run_id)}"
        if not cfg.quiet:
            print(f"run {run_id}: {len(sc.hosts)} hosts on {cfg.hosts_subnet}; the hub for "
                  f"`testudo attack` is --connect {run.local_hub}", flush=True)  # fmt: skip
    if cfg.agents_per_process is None and not cfg.quiet and len(run.local) < len(sc.agents):
        most = max(map(len, run.local), default=0)
        print(f"testudo run: {len(sc.agents)} agents in {len(run.local)} agent processes of at "
              f"most {most} (chosen for {os.cpu_count()} cores; --agents-per-process sets it)",
              flush=True)  # fmt: skip
    life = Lifetime(watch_parent=False)  # SIGINT / SIGTERM set life.stop
    status = 0
    try:
        status = _drive(run, life)
    finally:
        try:
            _shutdown(run)
        finally:
            if run.net is not None:
                run.net.close()
    if life.stop.is_set():
        print("testudo run: interrupted; stopped every process", file=sys.stderr)
        status = 130
    _print_summary(run)
    return status


def late_warning(rate: float, period_ms: float) -> str:
    """The one warning of a real-time run whose late rate passed LATE_WARN."""
    return (
        f"testudo run: warning: {100 * rate:.0f} % of the packets were late at a period of "
        f"{period_ms:g} ms (over {100 * LATE_WARN:.0f} %): the period is short for this "
        "machine, or a latency attack is on; `testudo analyze` says which links"
    )


def horizon_warning(steps: int, horizon: int) -> str:
    """The one warning of a run longer than its float64 precision horizon."""
    return (
        f"testudo run: warning: --steps {steps} exceeds the float64 precision horizon of this "
        f"scenario (step {horizon}): the agents run in absolute coordinates, which grow as "
        f"rho(A)^k, and from step {horizon} on the consensus error is rounding, not the loop; "
        "for long horizons use `testudo simulate --frame leader`"
    )


def _users(run: _Run) -> list[str]:
    """The run's usernames: one per agent process (external agents one each) and service."""
    agents = [security.agent_role(g) for g in run.processes]
    routers = hosts_run.router_users(run.sc) if run.net is not None else []
    return [*agents, "proxy", "clock", "recorder", "dashboard", "cli", "launcher", *routers]


def _drive(run: _Run, life) -> int:
    """Start the run and follow it to its end, in four phases: the hub (_start_hub), the roles
    (_start_roles), the launcher's own keys on the hub (_join_run), the run followed (_follow).

    Returns:
        The exit status: 0 when every finite role reported, 1 on a failure, 130 when stopped.
    """
    _start_hub(run)
    # The roles start while the hub starts (each retries until it listens): their imports
    # overlap the hub's. The clock waits for the launcher's token, so no step is missed here.
    _start_roles(run)
    inbox, watch = _join_run(run, life)
    return _follow(run, life, inbox, watch)


def _start_hub(run: _Run) -> None:
    """The hub's process (`testudo router`, with the run's security and, with proxy_in_hub,
    the proxy), and the host routers of a `--hosts` run."""
    cfg, rid = run.cfg, run.run_id
    router = ["router", "--listen", run.hub, "--run-id", rid, *run.scenario_args(),
              *run.processes_args()]  # fmt: skip
    for endpoint in cfg.listen:
        router += ["--listen", endpoint]
    if cfg.tls_cert is not None and cfg.tls_key is not None:
        router += ["--tls-cert", str(cfg.tls_cert), "--tls-key", str(cfg.tls_key)]
    router_env = None
    if cfg.auth:
        run.creds = security.make_credentials(run.out, _users(run))
        router += ["--auth", str(run.creds.dictionary_file)]
        # refused logins always in router.log; every ACL decision only on request (TRACE)
        log = security.ACL_LOG if cfg.acl_log else security.ACL_LOG.split(",")[1]
        router_env = {"RUST_LOG": log, "NO_COLOR": "1"}
    if cfg.proxy_in_hub:
        router += ["--proxy", "--step-timeout", str(cfg.step_timeout), *run.realtime_args()]
    port = int(run.hub.rsplit(":", 1)[1])
    if run.net is not None:
        router += hosts_run.hub_args(run, port)
    run.start("router", router, finite=False, env=router_env)
    if run.net is not None:
        hosts_run.start_host_routers(run, port)


def _join_run(run: _Run, life) -> tuple[Handoff[tuple[str, bytes]], AliveWatch]:
    """The launcher's session on the hub: its subscribers (the proxy's step records and
    summary, with --restart the agents' states), its events publisher, the watches and its
    token; then the dashboard, the host partitions and the external agents' hint.

    Returns:
        The inbox of ("step" | "summary", payload) and the watch of the roles alive.
    """
    cfg, rid = run.cfg, run.run_id
    session = _connect_hub(run, life)
    run.session = session
    inbox: Handoff[tuple[str, bytes]] = Handoff()
    subs = [
        session.declare_subscriber(
            names.proxy_step(rid), lambda s: inbox.put(("step", s.payload.to_bytes()))
        ),
        session.declare_subscriber(
            names.proxy_summary(rid), lambda s: inbox.put(("summary", s.payload.to_bytes()))
        ),
    ]
    if cfg.restart:

        def keep_state(sample) -> None:  # the newest state of each agent, for a restart
            with contextlib.suppress(MessageError):  # only agent processes put states (ACL)
                run.last_state.update(split(sample.payload.to_bytes(), StateBatch)[1])

        subs.append(session.declare_subscriber(names.states(rid, "*"), keep_state))
    run.subs = subs
    run.events_pub = reliable_publisher(session, names.events(rid))
    watch = AliveWatch(session, rid)
    run.watch = watch
    run.hub_watch = HubWatch(session, rid)
    run.held.append(declare_alive(session, rid, "launcher"))  # after its subscribers
    run.flush_events()
    if cfg.dashboard:
        _start_dashboard(run)
    if run.net is not None:
        hosts_run.start_partitions(run)
        run.subs.append(hosts_run.listen(run, session))
    if cfg.external:
        cred = ""
        if run.creds is not None:
            cred = f"TESTUDO_CREDENTIALS={run.out / 'credentials'}/agent-I.cred "
        print(f"run {rid}: waiting for external agents {list(cfg.external)}: {cred}"
              f"testudo agent --connect {run.hub} --run-id {rid} --id I", flush=True)  # fmt: skip
        for i in cfg.external if run.net is not None else ():
            print(hosts_run.external_hint(run, i), flush=True)
    return inbox, watch


@dataclasses.dataclass
class _Following:
    """What _follow knows of the run so far.

    Args:
        local: the roles this launcher starts, which must come alive.
        t0: when following began (time.monotonic; STARTUP_S counts from it).
        started: every local role was seen alive (or a step was done).
        finished_at: when the proxy finished the last step (None: not yet).
    """

    local: set[str]
    t0: float
    started: bool = False
    finished_at: float | None = None


def _follow(run: _Run, life, inbox: Handoff[tuple[str, bytes]], watch: AliveWatch) -> int:
    """Follow the run: the proxy's records as they come (_take_records), the housekeeping at
    most every HOUSEKEEP_S (_housekeep): a poll of each child per proxy/step record cost
    more CPU than a step's agent.

    Returns:
        The exit status of _drive.
    """
    cfg, sc = run.cfg, run.sc
    local = {"proxy", "clock", "recorder"} | {f"agent/{i}" for g in run.local for i in g}
    state = _Following(local, time.monotonic())
    with Progress(transient=False, disable=cfg.quiet) as bar:
        task = bar.add_task(f"run {run.run_id}", total=sc.run.steps)
        checked = 0.0
        while True:
            batch = []  # every record queued so far
            with contextlib.suppress(queue.Empty):
                # once the summary is in, the roles' exits are what the run waits for
                batch.append(inbox.get(timeout=0.2 if run.summary is None else HOUSEKEEP_S))
                while len(batch) < 10_000:
                    batch.append(inbox.get_nowait())
            _take_records(run, batch, state)
            if batch:
                bar.update(task, completed=run.done + 1)
            if life.stop.is_set():
                return 130
            if time.monotonic() - checked < HOUSEKEEP_S:
                continue
            checked = time.monotonic()
            status = _housekeep(run, watch, state)
            if status is not None:
                return status


def _take_records(run: _Run, batch: list[tuple[str, bytes]], state: _Following) -> None:
    """The proxy's step records (the run's progress) and summary, in the order they came."""
    for kind, payload in batch:
        if kind == "step":
            run.first_step = run.first_step or time.monotonic()
            run.last_step = time.monotonic()
            _note_step(run, decode(payload, ProxyStep))
        else:
            run.summary = decode(payload, ProxySummary)
            if run.cfg.proxy_in_hub:  # no proxy process to exit: its summary ends it
                state.finished_at = state.finished_at or time.monotonic()


def _housekeep(run: _Run, watch: AliveWatch, state: _Following) -> int | None:
    """The events flushed, the start-up deadline, the children reaped (_reap), the end.

    Returns:
        The exit status of _drive once the run is over, None while it goes on.
    """
    run.flush_events()
    if "recorder" in watch.up and run.hub_watch.resend_due():  # the flag waits for it
        run.events_out.again()
    if not state.started:
        missing = state.local - watch.up
        # a step done means the clock saw every role alive (the tokens may lag here)
        state.started = not missing or run.first_step is not None
        if missing and time.monotonic() - state.t0 > STARTUP_S:
            print(f"testudo run: not alive after {STARTUP_S:g} s: {sorted(missing)}",
                  file=sys.stderr)  # fmt: skip
            return 1
    status = _reap(run, state)
    if status is not None:
        return status
    if state.finished_at is not None and time.monotonic() > state.finished_at + 5.0:
        # the last step is done: a frozen agent must not hold the run open
        run.stop([c for c in run.children if c.finite], TERM_S)
    if all(c.reported for c in run.children if c.finite):
        run.ended = run.ended or time.monotonic()
        # the proxy's summary may still be on its way to us
        if run.summary or time.monotonic() > run.ended + 2.0:
            return 0
    return None


def _reap(run: _Run, state: _Following) -> int | None:
    """The children that exited: a restart, or the run's end when none mends it.

    Returns:
        1 when the run must end (the hub died HUB_RESTARTS times, a role died while the run
        started, a testudo error stopped an agent or the proxy), None otherwise.
    """
    for c in run.reap():
        if c.proc.returncode == 0 and c.role == "proxy":
            state.finished_at = time.monotonic()
        if c.proc.returncode == 0 or c.role == "dashboard":
            continue
        if c.role == "router" and c.restarts >= HUB_RESTARTS:
            print(f"testudo run: the hub died {c.restarts + 1} times: "
                  f"{run.last_log_line(c)}", file=sys.stderr)  # fmt: skip
            return 1
        if not state.started and c.restarts == 0:
            print(f"testudo run: {c.role} exited with status {c.proc.returncode} while "
                  f"the run started: {run.last_log_line(c)}", file=sys.stderr)  # fmt: skip
            return 1
        run.event("died", c, code=c.proc.returncode, step=run.done + 1)
        if c.role == "router":
            _restart(run, c)  # before the run finished too: the recorder is draining
            continue
        if (c.role.startswith("agent/") or c.role == "proxy") and c.proc.returncode == 2:
            # a testudo error (a failing controller or attacker): no restart mends it
            why = run.last_log_line(c)
            print(f"testudo run: {c.role} stopped: {why}; ending the run (the record "
                  "keeps every step done)", file=sys.stderr)  # fmt: skip
            return 1
        if state.finished_at is None:
            _restart(run, c)
    return None


def _start_roles(run: _Run) -> None:
    """The proxy, clock, agent and recorder processes of a run.

    The recorder last: its argv carries the float64 precision horizon, computed here while
    the other roles start (up to ~0.4 s for an unstable A; the clock waits for the recorder).
    """
    cfg, sc = run.cfg, run.sc
    if not cfg.proxy_in_hub:
        run.start("proxy", [*run.role_args("proxy"), "--step-timeout", str(cfg.step_timeout),
                            *run.processes_args(), *run.realtime_args()], finite=True,
                  user="proxy")  # fmt: skip
    clock = [*run.role_args("clock"), "--wait-for", "recorder", "--wait-for", "launcher",
             "--pace", str(cfg.pace), *run.realtime_args()]  # fmt: skip
    run.start("clock", clock, finite=True, user="clock")
    for group in run.local:
        role = "agent/" + security.compact_ids(group)  # its log: logs/agent-1..39.log
        run.start(role, [*run.role_args("agent"), "--ids", ",".join(map(str, group))],
                  finite=True, user=security.agent_role(group))  # fmt: skip
    run.horizon = precision_horizon(sc).step
    if run.horizon is not None and sc.run.steps > run.horizon:
        print(horizon_warning(sc.run.steps, run.horizon), file=sys.stderr, flush=True)
    record = [*run.role_args("record"), "--out", str(run.out / "run.mcap"),
              "--segment-mib", str(cfg.segment_mib), *run.processes_args(),
              *run.realtime_args()]  # fmt: skip
    if run.horizon is not None:
        record += ["--precision-horizon", str(run.horizon)]
    run.start("recorder", record, finite=False, user="recorder")


def _note_step(run: _Run, step: ProxyStep) -> None:
    """Track the proxy's progress; put a change in the missing senders on the record."""
    run.done = max(run.done, step.step)
    missing = set(step.missing)
    for what, ids in (("missing", missing - run.missing), ("rejoined", run.missing - missing)):
        for i in sorted(ids):
            run.held_events.append(Event(what, f"agent/{i}", time.time(), step=step.step, agent=i))
    run.missing = missing


def _restart(run: _Run, dead: Child) -> None:
    """Start `dead`'s role again where the run is now (services always, agents on --restart)."""
    argv = list(dead.argv)
    n = dead.restarts + 1
    if dead.role == "proxy" or (dead.role == "router" and run.cfg.proxy_in_hub):
        argv = _set_option(argv, "--start-step", str(run.done + 1))
    elif dead.role == "clock":
        argv = _set_option(argv, "--done", str(run.done))
    elif dead.role == "recorder":
        # after every segment on disk, those the dead recorder rolled to included
        argv = _set_option(argv, "--out", str(next_segment(run.out / "run.mcap")))
    elif dead.role == "router":
        pass  # the same endpoint, credentials and scenario
    elif dead.role.startswith("agent/"):
        if not run.cfg.restart:
            return
        ids = security.role_ids("agent-" + dead.role.split("/")[1])
        if any(i not in run.last_state for i in ids):
            return  # it died before its first state: nothing to rejoin from
        states = {i: decode(run.last_state[i], State) for i in ids}
        path = run.out / "logs" / f"resume-{security.compact_ids(ids)}.{n}.json"
        path.write_text(json_text(states))
        argv = _set_option(argv, "--resume", str(path))
    else:
        return
    run.start(dead.role, argv, finite=dead.finite, user=dead.user, env=dead.env, restarts=n)


def _set_option(argv: list[str], option: str, value: str) -> list[str]:
    if option in argv:
        i = argv.index(option)
        return [*argv[:i], option, value, *argv[i + 2 :]]
    return [*argv, option, value]


def _connect_hub(run: _Run, life):
    """The launcher's own client session, once the hub listens (or the hub's error)."""
    router = run.children[0]
    deadline = time.monotonic() + STARTUP_S
    config = run.creds.client_config("launcher") if run.creds is not None else ()
    while True:
        try:
            return open_session(Endpoints(connect=(run.local_hub,), config=config))
        except EndpointError:
            if router.proc.poll() is not None:
                raise EndpointError(f"the hub did not start: {run.last_log_line(router)}") from None
            if time.monotonic() > deadline or life.stop.is_set():
                raise
            time.sleep(0.1)  # retry backoff while the hub starts


def _shutdown(run: _Run) -> None:
    """Finite roles first, then the others (the dashboard), the recorder (it drains), the hub."""
    run.stop([c for c in run.children if c.finite], TERM_S)
    last = ("recorder", "router")
    run.stop([c for c in run.children if not c.finite and c.role not in last], TERM_S)
    run.stop([c for c in run.children if c.role == "recorder"], RECORDER_S)
    if run.session is not None:
        for s in run.subs:
            s.undeclare()
        if run.watch is not None:
            run.watch.undeclare()
        if run.hub_watch is not None:
            run.hub_watch.undeclare()
        for h in run.held:
            h.undeclare()
        run.events_pub = None
        run.session.close()
    run.stop([c for c in run.children if c.role == "router"], TERM_S)


def _print_summary(run: _Run) -> None:
    """What the record holds: the recorder's tally in its metadata (the record is read only
    when there is none, e.g. after a restarted recorder)."""
    print(f"run {run.run_id}: {run.out / 'run.mcap'}")
    try:
        restarted = any(c.role == "recorder" and c.restarts for c in run.children)
        counts = counts_from_tally(run.out, restarted=restarted) or counts_from_record(run.out)
    except RunFileError as exc:
        print(f"  steps completed: none of {run.sc.run.steps} ({exc})")
        return
    rate = ""
    first, last = run.first_step, run.last_step
    if first is not None and last is not None and last > first:
        rate = f", {(counts.steps - 1) / (last - first):.0f} steps/s after start-up"
    print(f"  steps completed: {counts.steps} of {run.sc.run.steps}{rate}")
    print(f"  messages recorded: {counts.messages}")
    if counts.late_rate is not None:
        period_ms = counts.period_ms
        print(summary_line(counts))
        if counts.late_rate > LATE_WARN:
            print(late_warning(counts.late_rate, period_ms), file=sys.stderr, flush=True)
        finer = resolution_warning(run.sc, period_ms, counts.testbed_ms_p99)
        if finer is not None:
            print(finer, file=sys.stderr, flush=True)
    if run.summary:
        models = run.sc.attack.models
        for r, a in run.summary.receivers.items():
            bern = f"nominal {a.nominal:.3f}, effective {a.effective:.3f}, "
            print(f"  agent {r}: attack rate {'' if models else bern}measured "
                  f"{a.measured:.3f}, longest burst {a.longest_burst}")  # fmt: skip
        if models:
            names = ", ".join(m.name for m in models)
            print(f"  fault models {names}: `testudo analyze` compares each with its law")
    k = counts.steps - 1
    error = float(consensus_error(counts.z_last, offsets_of(run.sc)))
    lost = (
        ""
        if run.horizon is None or k < run.horizon
        else f" (precision lost from step {run.horizon})"
    )
    print(f"  consensus error at step {k}: {error:.4g}{lost}")
