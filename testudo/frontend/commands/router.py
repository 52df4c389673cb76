"""`testudo router`: the run's Zenoh hub."""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
from pathlib import Path

import zenoh

from testudo.agents.timing import Timing
from testudo.frontend.commands.flags import Repeatable, endpoints, processes_flag, run_id_flag
from testudo.frontend.errors import UsageError
from testudo.model.scenario import load_scenario
from testudo.network import security
from testudo.network.proxy import Proxy
from testudo.network.proxy_realtime import RealtimeProxy
from testudo.network.role import Lifetime, declare_alive, serve_scenario, take_priority
from testudo.network.session import open_session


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
    refused = take_priority()  # a real-time run's hub (before its session's threads start)
    if refused:
        print(refused, file=sys.stderr, flush=True)
    zenoh.init_log_from_env_or("error")  # RUST_LOG=security.ACL_LOG shows every denial
    sc = (load_scenario(scenario, realtime=realtime).with_overrides(steps=steps, seed=seed)
          if scenario else None)  # fmt: skip
    life = Lifetime()
    listen = listen or ("tcp/127.0.0.1:7447",)  # not the default: append would add to it
    ep = endpoints(connect, listen, mode="router", cfg=cfg, tls_ca=tls_ca)
    extra: tuple[tuple[str, str], ...] = ()
    if auth is not None:
        behind = _routers(routers)
        extra += security.router_config(security.load_dictionary(auth), run_id_flag(run_id),
                                        routers=behind, uplink=uplink)  # fmt: skip
    if uplink is not None:
        extra += security.client_config_from_env()  # its own login on the hub
    if tls_cert is not None and tls_key is not None:
        extra += security.tls_listen_config(security.TestCA(Path(), tls_key, tls_cert))
    session = open_session(dataclasses.replace(ep, config=extra + ep.config))
    try:
        held = []
        if run_id is not None:
            run_id = run_id_flag(run_id)
            if sc is not None:
                held.append(serve_scenario(session, run_id, sc, processes=groups))
            if uplink is None:  # a host's router is not the hub
                held.append(declare_alive(session, run_id, "router"))
        hosted = None
        if proxy and sc is not None and run_id is not None:
            try:
                if realtime or sc.run.realtime:
                    hosted = RealtimeProxy(
                        session,
                        run_id,
                        sc,
                        life,
                        processes=groups,
                        period_ns=Timing.of(sc, speed=speed).period_ns,
                    )
                else:
                    hosted = Proxy(session, run_id, sc, life, step_timeout=step_timeout,
                                   start_step=start_step, processes=groups)  # fmt: skip
            except ValueError as exc:
                raise UsageError(f"--processes: {exc}") from None
            threading.Thread(target=hosted.run, name="proxy", daemon=True).start()
        while not life.stop.wait(0.2):
            if life.done():
                break
        if hosted is not None:
            hosted.close()
        for h in held:
            h.undeclare()
        return 0
    finally:
        session.close()


def _routers(path: Path | None) -> dict[str, tuple[str, ...]]:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {str(k): tuple(map(str, v)) for k, v in data.items()}
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise UsageError(f"--routers {path}: expected a JSON object of lists: {exc}") from None
