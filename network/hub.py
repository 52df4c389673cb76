"""The run's Zenoh hub (`testudo router`): a router-mode session that guards the run's keys
(network/security.py), serves its scenario and may host its attack proxy
(network/proxy_factory.py) in its own session, where a packet takes 2 hops instead of 4.

The command (testudo/frontend/commands/router.py) parses the flags and calls `hub_endpoints`
then `run_hub`; every role keeps its logic here, in the wire layer, behind a thin command.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Mapping
from pathlib import Path

import zenoh

from testudo.model.scenario import Scenario
from testudo.network import security
from testudo.network.proxy import STEP_TIMEOUT_S, Proxy
from testudo.network.proxy_factory import build_proxy
from testudo.network.role import Lifetime, declare_alive, serve_scenario
from testudo.network.session import Endpoints, open_session
from testudo.network.tls import TestCA, tls_listen_config

POLL_S = 0.2  # how often the hub looks at its lifetime


@dataclasses.dataclass(frozen=True)
class HostedProxy:
    """The options of the proxy a hub hosts (those of `testudo proxy`).

    Args:
        realtime: a real-time run (also when the scenario says so).
        speed: real time: the run's speed (period dt / speed).
        step_timeout: lockstep: seconds to wait for a silent agent's packet.
        start_step: lockstep: the first step (a restarted hub; the attack is fast-forwarded).
    """

    realtime: bool = False
    speed: float = 1.0
    step_timeout: float = STEP_TIMEOUT_S
    start_step: int = 0


def hub_endpoints(
    ep: Endpoints,
    *,
    run_id: str | None = None,
    auth: Path | None = None,
    routers: Mapping[str, tuple[str, ...]] | None = None,
    uplink: str | None = None,
    tls: tuple[Path, Path] | None = None,
) -> Endpoints:
    """The hub's endpoints with its security in front of their config.

    Args:
        ep: the router-mode endpoints of the flags.
        run_id: the run whose keys `auth` guards (needed with `auth`).
        auth: the run's user:password dictionary: only those users, each on its own keys.
        routers: with `auth`: each host router's username -> the agent processes behind it.
        uplink: with `auth`: this is a host's router, and this interface leads to the hub; it
            logs in there with security.CREDENTIALS_ENV.
        tls: (certificate, private key) for tls/HOST:PORT listen endpoints.

    Raises:
        EndpointError: an unreadable or malformed dictionary or credentials file.
    """
    extra: security.Fragment = ()
    if auth is not None:
        assert run_id is not None, "auth needs the run it guards"
        creds = security.load_dictionary(auth)
        extra += security.router_config(creds, run_id, routers=routers or {}, uplink=uplink)
    if uplink is not None:
        extra += security.client_config_from_env()  # its own login on the hub
    if tls is not None:
        cert, key = tls
        extra += tls_listen_config(TestCA(Path(), key, cert))
    return dataclasses.replace(ep, config=extra + ep.config)


def run_hub(
    ep: Endpoints,
    life: Lifetime,
    *,
    run_id: str | None = None,
    sc: Scenario | None = None,
    processes: list[list[int]] | None = None,
    hub: bool = True,
    proxy: HostedProxy | None = None,
) -> int:
    """Open the hub's session and hold it until `life` is done.

    Args:
        ep: the hub's endpoints (hub_endpoints).
        life: the hub's lifetime (stopped from outside).
        run_id: the run it serves, if any.
        sc: the scenario it serves to processes that join without one (needs `run_id`).
        processes: the agents of each agent process (served with the scenario, and the hosted
            proxy's).
        hub: declare the run's "router" role (False for a host's router, which is not the hub).
        proxy: host the run's attack proxy with these options (needs `run_id` and `sc`).

    Returns:
        0, once `life` is done.

    Raises:
        ScenarioError: the scenario holds what a proxy cannot host.
        ArgumentError: `processes` does not host every agent once (the hosted proxy).
    """
    session = open_session(ep)
    try:
        held: list[zenoh.Queryable | zenoh.LivelinessToken] = []
        if run_id is not None:
            if sc is not None:
                held.append(serve_scenario(session, run_id, sc, processes=processes))
            if hub:
                held.append(declare_alive(session, run_id, "router"))
        hosted = _host(session, run_id, sc, life, processes, proxy)
        while not life.stop.wait(POLL_S):
            if life.done():
                break
        if hosted is not None:
            hosted.close()
        for h in held:
            h.undeclare()
        return 0
    finally:
        session.close()


def _host(
    session: zenoh.Session,
    run_id: str | None,
    sc: Scenario | None,
    life: Lifetime,
    processes: list[list[int]] | None,
    options: HostedProxy | None,
) -> Proxy | None:
    """The hosted proxy, running on its own thread in the hub's session (None: none hosted)."""
    if options is None or sc is None or run_id is None:
        return None
    hosted = build_proxy(
        session,
        run_id,
        sc,
        life,
        processes=processes,
        realtime=options.realtime,
        speed=options.speed,
        step_timeout=options.step_timeout,
        start_step=options.start_step,
    )
    threading.Thread(target=hosted.run, name="proxy", daemon=True).start()
    return hosted
