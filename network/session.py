"""Zenoh sessions for every testudo process, from one helper (as in zenoh-python's examples).

Defaults are safe and embedded: loopback only, multicast and gossip scouting off. A run's hub
is a router-mode session listening on a free loopback port; every other process is a client
connected to it (leaf-to-leaf traffic through a hub needs client leaves). Across machines the
same processes take `--connect` / `--listen` endpoints instead.

Publishers are declared RELIABLE with BLOCK congestion control: the attack proxy must be the
only thing in a run that loses a message.

A client that loses its hub retries it every 0.1 s, growing to 0.5 s (Zenoh's default grows
1 s -> 4 s): measured here, a client of a hub killed and started again 0.2 s later got its
first message through 1.4-1.9 s after the kill, 3-7 s with the default (network/reconnect.py).
"""

from __future__ import annotations

import dataclasses
import json
import socket

import zenoh

from testudo.model.errors import EndpointError

# Real time: one worker thread per Zenoh runtime (the default starts several per session).
# With a dozen processes on a few cores, each hop woke more threads than the message needed:
# on formation-wedge at 10 ms this cut the CPU the run's roles use and the testbed's latency
# (docs/performance.md). The launcher gives it to a real-time run's roles (ZENOH_RUNTIME).
REALTIME_RUNTIME = (
    "(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
    "rx: (worker_threads: 1), net: (worker_threads: 1))"
)
RUNTIME_ENV = "ZENOH_RUNTIME"
CLIENT_RETRY = "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 1.5}"


@dataclasses.dataclass(frozen=True)
class Endpoints:
    """Where a session connects and listens, and as what (`client` or `router`)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str = "client"
    config: tuple[tuple[str, str], ...] = ()  # extra (key, json5 value) pairs: --cfg KEY:VALUE


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(ep: Endpoints) -> zenoh.Config:
    """The Zenoh config of an endpoint set: its mode and endpoints, scouting off, the
    client's retry, then every --cfg KEY:VALUE.

    Args:
        ep: the mode, the connect and listen endpoints and any --cfg KEY:VALUE.

    Raises:
        EndpointError: a mode that is not client, peer or router, a client with nothing to
            connect to, or a bad --cfg (one line naming the flag).
    """
    if ep.mode not in ("client", "peer", "router"):
        raise EndpointError(f"--mode: {ep.mode!r} is not one of client, peer, router")
    if ep.mode == "client" and not ep.connect:
        raise EndpointError(
            "--connect: a client needs at least one endpoint, e.g. tcp/127.0.0.1:7447"
        )
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(ep.mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(list(ep.connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(ep.listen)))
    if ep.mode == "client":
        c.insert_json5("connect/retry", CLIENT_RETRY)  # before --cfg: a user may override it
    for key, value in ep.config:
        try:
            c.insert_json5(key, value)
        except Exception as exc:  # zenoh raises its own ZError for a bad key or value
            raise EndpointError(f"--cfg {key}:{value}: {exc}") from None
    return c


def open_session(ep: Endpoints) -> zenoh.Session:
    """Open a session, or raise EndpointError naming the endpoint that could not be used."""
    try:
        return zenoh.open(zenoh_config(ep))
    except EndpointError:
        raise
    except Exception as exc:
        where = ", ".join(ep.listen or ep.connect) or "(no endpoint)"
        raise EndpointError(f"cannot open a Zenoh {ep.mode} session at {where}: {exc}") from None


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that never drops: reliable, and blocking when the network is congested."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def express_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A reliable, blocking publisher that Zenoh sends at once, never batched with the next
    message: real time's packets and inboxes, where a message waiting for company is late."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        express=True,
    )
