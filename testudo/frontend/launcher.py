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

This module checks the options and runs a launch (launch). The rest of the launcher is three
modules: testudo/frontend/run_processes.py (the options, the assignment, each role's
environment, and Run: start, events, reap, stop), testudo/frontend/run_drive.py (the phases:
the hub, the roles, the launcher's session, the run followed to its end, the shutdown) and
testudo/frontend/run_report.py (the summary printed at the end). Launch, role_env, the
assignment's functions, the warnings and the constants are re-exported here.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from testudo.agents.detector import ResidualModel
from testudo.agents.plugin_attack import proxy_problem
from testudo.frontend import hosts_run
from testudo.frontend.errors import UsageError
from testudo.frontend.run_drive import HOUSEKEEP_S as HOUSEKEEP_S
from testudo.frontend.run_drive import HUB_RESTARTS as HUB_RESTARTS
from testudo.frontend.run_drive import RECORDER_S as RECORDER_S
from testudo.frontend.run_drive import STARTUP_S as STARTUP_S
from testudo.frontend.run_drive import drive, shutdown
from testudo.frontend.run_drive import horizon_warning as horizon_warning
from testudo.frontend.run_processes import PROCESSES_PER_CORE as PROCESSES_PER_CORE
from testudo.frontend.run_processes import REALTIME_FIFO as REALTIME_FIFO
from testudo.frontend.run_processes import REALTIME_NICE as REALTIME_NICE
from testudo.frontend.run_processes import SMALL_FLEET as SMALL_FLEET
from testudo.frontend.run_processes import TERM_S as TERM_S
from testudo.frontend.run_processes import Child as Child
from testudo.frontend.run_processes import Launch as Launch
from testudo.frontend.run_processes import Run
from testudo.frontend.run_processes import agent_groups as agent_groups
from testudo.frontend.run_processes import assignment as assignment
from testudo.frontend.run_processes import default_per_process as default_per_process
from testudo.frontend.run_processes import role_env as role_env
from testudo.frontend.run_report import LATE_WARN as LATE_WARN
from testudo.frontend.run_report import late_warning as late_warning
from testudo.frontend.run_report import print_summary
from testudo.logformat import names
from testudo.model.scenario import Scenario, load_scenario
from testudo.network.role import Lifetime
from testudo.network.session import free_port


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
    run = Run(cfg, sc, run_id, out, hub)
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
        status = drive(run, life)
    finally:
        try:
            shutdown(run)
        finally:
            if run.net is not None:
                run.net.close()
    if life.stop.is_set():
        print("testudo run: interrupted; stopped every process", file=sys.stderr)
        status = 130
    print_summary(run)
    return status
