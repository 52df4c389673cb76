"""`testudo router`: the run's Zenoh hub (its logic: testudo.network.hub)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import zenoh

from testudo.frontend.commands.flags import Repeatable, endpoints, processes_flag, run_id_flag
from testudo.frontend.errors import UsageError
from testudo.model.errors import ArgumentError
from testudo.model.scenario import load_scenario
from testudo.network.hub import HostedProxy, hub_endpoints, run_hub
from testudo.network.role import Lifetime, take_priority


def router(
    *,
    listen: Repeatable = (),
    connect: Repeatable = (),
    run_id: str | None = None,
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    auth: Path | None = None,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    proxy: bool = False,
    step_timeout: float = 2.0,
    start_step: int = 0,
    cfg: Repeatable = (),
    processes: str | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    routers: Path | None = None,
    uplink: str | None = None,
    tls_ca: Path | None = None,
) -> int:
    """The run's Zenoh hub (a router-mode session); with --run-id and --scenario it serves the
    scenario to processes that join without one.

    Args:
        listen: endpoints to listen on (repeatable; default tcp/127.0.0.1:7447).
        connect: other routers to connect to (repeatable).
        run_id: the run whose scenario to serve.
        scenario: the scenario TOML file to serve.
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        auth: the run's user:password dictionary: admit only those users, each on its own keys
            (network/security access control; needs --run-id).
        tls_cert: server certificate for tls/HOST:PORT endpoints (with --tls-key).
        tls_key: the certificate's private key.
        proxy: host the run's attack proxy in the hub's own session (needs --run-id and
            --scenario): a packet then takes 2 hops, agent -> hub -> agent, instead of 4. The
            hub's session is trusted; the access control sits on its links.
        step_timeout: the hosted proxy's --step-timeout.
        start_step: the hosted proxy's first step (a restarted hub; the attack is
            fast-forwarded).
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
        processes: the agents of each agent process (process names, e.g. 0..3,4..6): served
            with the scenario, and the hosted proxy's (default: one process per agent).
        realtime: a real-time run: --scenario FILE read in real-time mode (as `testudo run
            --realtime` gives it), and the hosted proxy runs in real time (docs/realtime.md).
        speed: real time: the run's speed (period dt / speed).
        routers: with --auth: a JSON file mapping each host router's username to the agent
            processes behind it (`run --hosts`); each is granted their keys.
        uplink: with --auth: this is a host's router, and this interface leads to the hub
            (whose ACL checks what passes it); it logs in there with TESTUDO_CREDENTIALS.
        tls_ca: the CA certificate that --connect tls/... endpoints must be signed by.
    """
    groups = processes_flag(processes)
    tls = _check(run_id, scenario, auth, proxy, step_timeout, start_step, tls_cert, tls_key)
    refused = take_priority()  # a real-time run's hub (before its session's threads start)
    if refused:
        print(refused, file=sys.stderr, flush=True)
    zenoh.init_log_from_env_or("error")  # RUST_LOG=security.ACL_LOG shows every denial
    sc = (load_scenario(scenario, realtime=realtime).with_overrides(steps=steps, seed=seed)
          if scenario else None)  # fmt: skip
    life = Lifetime()
    run_id = run_id_flag(run_id) if run_id is not None else None
    listen = listen or ("tcp/127.0.0.1:7447",)  # not the default: append would add to it
    ep = hub_endpoints(
        endpoints(connect, listen, mode="router", cfg=cfg, tls_ca=tls_ca),
        run_id=run_id,
        auth=auth,
        routers=_routers(routers) if auth is not None else None,
        uplink=uplink,
        tls=tls,
    )
    hosted = HostedProxy(realtime, speed, step_timeout, start_step) if proxy else None
    try:
        return run_hub(
            ep, life, run_id=run_id, sc=sc, processes=groups, hub=uplink is None, proxy=hosted
        )
    except ArgumentError as exc:  # the hosted proxy's processes
        raise UsageError(f"--processes: {exc}") from None


def _check(
    run_id: str | None,
    scenario: Path | None,
    auth: Path | None,
    proxy: bool,
    step_timeout: float,
    start_step: int,
    tls_cert: Path | None,
    tls_key: Path | None,
) -> tuple[Path, Path] | None:
    """router's flags that go together, checked (as in `router`); the TLS pair, if given."""
    if scenario is not None and run_id is None:
        raise UsageError("--scenario: needs --run-id (the run it belongs to)")
    if auth is not None and run_id is None:
        raise UsageError("--auth: needs --run-id (the run whose keys it guards)")
    if proxy and (run_id is None or scenario is None):
        raise UsageError("--proxy: needs --run-id and --scenario (the run it serves)")
    if step_timeout <= 0:
        raise UsageError(f"--step-timeout: must be positive, got {step_timeout:g}")
    if start_step < 0:
        raise UsageError(f"--start-step: must be at least 0, got {start_step}")
    if (tls_cert is None) != (tls_key is None):
        raise UsageError("--tls-cert and --tls-key: give both or neither")
    return (tls_cert, tls_key) if tls_cert is not None and tls_key is not None else None


def _routers(path: Path | None) -> dict[str, tuple[str, ...]]:
    """--routers: each host router's username -> the agent processes behind it ({}: none)."""
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {str(k): tuple(map(str, v)) for k, v in data.items()}
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise UsageError(f"--routers {path}: expected a JSON object of lists: {exc}") from None
