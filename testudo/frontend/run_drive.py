"""The phases of a `testudo run` once its options are checked (drive): the hub (_start_hub),
the roles (start_roles), the launcher's own session on the hub (_join_run), the run followed to
its end (_follow: the proxy's step records, the start-up deadline, a dead role restarted or the
run ended), then the way down (shutdown: the finite roles, the dashboard, the recorder, which
drains, and last the hub).

The processes themselves (start, events, reap, stop) are testudo/frontend/run_processes.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import sys
import threading
import time

from rich.progress import Progress

from testudo.agents.precision import precision_horizon
from testudo.frontend import hosts_run
from testudo.frontend.run_processes import TERM_S, Child, Run
from testudo.logformat import names
from testudo.logformat.mcap_log import next_segment
from testudo.model.errors import EndpointError, MessageError
from testudo.model.messages import (
    Event,
    ProxyStep,
    ProxySummary,
    State,
    StateBatch,
    decode,
    json_text,
    split,
)
from testudo.network import security
from testudo.network.handoff import Handoff
from testudo.network.reconnect import HubWatch
from testudo.network.role import AliveWatch, declare_alive
from testudo.network.session import Endpoints, open_session, reliable_publisher

RECORDER_S = 15.0  # the recorder may need to drain
STARTUP_S = 60.0  # every local role alive by then
HOUSEKEEP_S = 0.05  # children polled, events flushed at most this often
HUB_RESTARTS = 5  # a hub that dies more often ends the run


def drive(run: Run, life) -> int:
    """Start the run and follow it to its end, in four phases: the hub (_start_hub), the roles
    (start_roles), the launcher's own keys on the hub (_join_run), the run followed (_follow).

    Returns:
        The exit status: 0 when every finite role reported, 1 on a failure, 130 when stopped.
    """
    _start_hub(run)
    # The roles start while the hub starts (each retries until it listens): their imports
    # overlap the hub's. The clock waits for the launcher's token, so no step is missed here.
    start_roles(run)
    inbox, watch = _join_run(run, life)
    return _follow(run, life, inbox, watch)


def _start_hub(run: Run) -> None:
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


def _users(run: Run) -> list[str]:
    """The run's usernames: one per agent process (external agents one each) and service."""
    agents = [security.agent_role(g) for g in run.processes]
    routers = hosts_run.router_users(run.sc) if run.net is not None else []
    return [*agents, "proxy", "clock", "recorder", "dashboard", "cli", "launcher", *routers]


def start_roles(run: Run) -> None:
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


def horizon_warning(steps: int, horizon: int) -> str:
    """The one warning of a run longer than its float64 precision horizon."""
    return (
        f"testudo run: warning: --steps {steps} exceeds the float64 precision horizon of this "
        f"scenario (step {horizon}): the agents run in absolute coordinates, which grow as "
        f"rho(A)^k, and from step {horizon} on the consensus error is rounding, not the loop; "
        "for long horizons use `testudo simulate --frame leader`"
    )


def _join_run(run: Run, life) -> tuple[Handoff[tuple[str, bytes]], AliveWatch]:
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


def _connect_hub(run: Run, life):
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


def _start_dashboard(run: Run) -> None:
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


def _follow(run: Run, life, inbox: Handoff[tuple[str, bytes]], watch: AliveWatch) -> int:
    """Follow the run: the proxy's records as they come (_take_records), the housekeeping at
    most every HOUSEKEEP_S (_housekeep): a poll of each child per proxy/step record cost
    more CPU than a step's agent.

    Returns:
        The exit status of drive.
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


def _take_records(run: Run, batch: list[tuple[str, bytes]], state: _Following) -> None:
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


def _note_step(run: Run, step: ProxyStep) -> None:
    """Track the proxy's progress; put a change in the missing senders on the record."""
    run.done = max(run.done, step.step)
    missing = set(step.missing)
    for what, ids in (("missing", missing - run.missing), ("rejoined", run.missing - missing)):
        for i in sorted(ids):
            run.held_events.append(Event(what, f"agent/{i}", time.time(), step=step.step, agent=i))
    run.missing = missing


def _housekeep(run: Run, watch: AliveWatch, state: _Following) -> int | None:
    """The events flushed, the start-up deadline, the children reaped (_reap), the end.

    Returns:
        The exit status of drive once the run is over, None while it goes on.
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


def _reap(run: Run, state: _Following) -> int | None:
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
            restart(run, c)  # before the run finished too: the recorder is draining
            continue
        if (c.role.startswith("agent/") or c.role == "proxy") and c.proc.returncode == 2:
            # a testudo error (a failing controller or attacker): no restart mends it
            why = run.last_log_line(c)
            print(f"testudo run: {c.role} stopped: {why}; ending the run (the record "
                  "keeps every step done)", file=sys.stderr)  # fmt: skip
            return 1
        if state.finished_at is None:
            restart(run, c)
    return None


def restart(run: Run, dead: Child) -> None:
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


def shutdown(run: Run) -> None:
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
