"""`testudo run`: a whole run as separate processes over Zenoh (testudo.frontend.launcher)."""

from __future__ import annotations

from pathlib import Path

from testudo.frontend.commands.arg_types import EndpointList, ScenarioArg
from testudo.frontend.commands.flags import run_id_flag
from testudo.frontend.errors import UsageError
from testudo.frontend.launcher import Launch, launch


def run(
    scenario: ScenarioArg,
    /,
    *,
    out: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    pace: float = 0.0,
    no_dashboard: bool = False,
    agents_per_process: int | None = None,
    run_id: str | None = None,
    port: int | None = None,
    external: tuple[int, ...] = (),
    quiet: bool = False,
    restart: bool = False,
    step_timeout: float = 2.0,
    no_auth: bool = False,
    acl_log: bool = False,
    listen: EndpointList = (),
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    segment_mib: int = 0,
    proxy_in_hub: bool = False,
    realtime: bool = False,
    speed: float = 1.0,
    hosts: bool = False,
    hosts_subnet: str = "10.237.0.0/24",
    tls_ca: Path | None = None,
) -> int:
    """Run a scenario as separate processes over Zenoh and record DIR/run.mcap.

    Args:
        scenario: the scenario TOML file.
        out: the run's folder (default: a fresh runs/<timestamp>-<run_id>/).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        pace: cap the step rate at this many steps per second (0 = as fast as lockstep goes).
        no_dashboard: do not start the dashboard.
        agents_per_process: host this many agents in each agent process (default: one each
            for a fleet of up to 16 agents, else one process per core, as even as can be;
            the run says what it chose).
        run_id: the run id (default: a fresh one).
        port: the hub's loopback TCP port (default: a free one).
        external: agent ids NOT started here: they join with `testudo agent --connect`.
        quiet: no progress bar.
        restart: start a dead agent process again; it rejoins from its last state.
        step_timeout: seconds the proxy waits for a silent agent before stepping without it.
        no_auth: an open router (no per-run credentials, no access control): debugging only.
        acl_log: the router logs every access decision to DIR/logs/router.log (large).
        listen: extra endpoints the hub listens on, for agents on other hosts, e.g.
            tls/0.0.0.0:7448 (repeatable; the run's own processes stay on loopback).
        tls_cert: the hub's certificate for tls/ endpoints (with --tls-key).
        tls_key: the certificate's private key.
        segment_mib: the recorder rolls to DIR/run.001.mcap, ... once a file holds this many
            MiB (bounded recorder memory for very long runs; 0 = one run.mcap). Each segment
            opens alone; `testudo analyze DIR` reads them all.
        proxy_in_hub: the hub's process hosts the attack proxy: a packet takes 2 hops instead
            of 4 (faster lockstep on graphs with cycles); a dead hub then ends the run, where a
            proxy process of its own is restarted.
        realtime: wall-clock real time (also when the file says run.mode = "realtime"): a
            tick every period, each packet judged against its receiver's deadline, a frozen
            agent catching up (docs/realtime.md); warns once if over 10 % come late.
        speed: real time: run this many times faster than dt (the period is dt / speed).
        hosts: run on the scenario's [[hosts]]: one network namespace per host, joined by
            tbf-shaped veth links, a Zenoh router on each (needs root or CAP_NET_ADMIN;
            docs/hosts.md). Without it the same file runs on loopback.
        hosts_subnet: --hosts: the one test subnet of the hosts' addresses (refused if any
            address or route on the machine overlaps it).
        tls_ca: --hosts with --tls-cert/--tls-key: the CA that signed the hub's certificate;
            the host routers then reach the hub over tls/ (the certificate names the first
            host's address, 10.237.0.1 by default).
    """
    cfg = Launch(scenario, out=out, steps=steps, seed=seed, pace=pace, dashboard=not no_dashboard,
                 agents_per_process=agents_per_process, run_id=run_id, port=port,
                 external=tuple(external), quiet=quiet, restart=restart, step_timeout=step_timeout,
                 auth=not no_auth, acl_log=acl_log, listen=tuple(listen), tls_cert=tls_cert,
                 tls_key=tls_key, segment_mib=segment_mib, proxy_in_hub=proxy_in_hub,
                 realtime=realtime, speed=speed, hosts=hosts, hosts_subnet=hosts_subnet,
                 tls_ca=tls_ca)  # fmt: skip
    return launch(_checked(cfg))


def _checked(cfg: Launch) -> Launch:
    """`cfg`, once the flags that go together do and the run id and the numbers are valid (the
    checks that need the scenario are the launcher's, testudo.frontend.launcher).

    Args:
        cfg: the run's options, as the flags give them.

    Raises:
        UsageError: --tls-cert without --tls-key (or the other way round), a bad --run-id, a
            negative --segment-mib, --tls-ca without --hosts and a certificate, or a
            --step-timeout that is not positive.
    """
    if (cfg.tls_cert is None) != (cfg.tls_key is None):
        raise UsageError("--tls-cert and --tls-key go together")
    run_id_flag(cfg.run_id or "x")
    if cfg.segment_mib < 0:
        raise UsageError(f"--segment-mib: must be 0 (off) or positive, got {cfg.segment_mib}")
    if cfg.tls_ca is not None and not (cfg.hosts and cfg.tls_cert is not None):
        raise UsageError("--tls-ca: goes with --hosts and --tls-cert/--tls-key")
    if cfg.step_timeout <= 0:
        raise UsageError(f"--step-timeout: must be positive, got {cfg.step_timeout:g}")
    return cfg
