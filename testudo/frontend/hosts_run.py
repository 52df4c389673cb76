"""`testudo run --hosts`: the launcher's part of a run on the scenario's [[hosts]].

The network itself is testudo.network.hosts (namespaces, veths, tbf); this module places the
run's processes on it, and keeps the launcher's own changes to hooks:

- the hub, the proxy, the clock, the recorder and the first host's agents run in the first
  host's namespace; every other host runs its own Zenoh router (`testudo router --uplink`)
  and its agents. In every host namespace the local router listens on the same
  `tcp/127.0.0.1:PORT` as the hub does in its own, so each role's `--connect` is unchanged;
  each host router connects to the hub at `tcp/<first host's address>:PORT`;
- the dashboard runs in the first host's namespace too, and serves on its 127.0.0.1; the
  launcher, which stays in the machine's own namespace, forwards the machine's 127.0.0.1 at
  the same port (else a free one) to it (network/forward.py), so a browser on the machine
  opens the printed URL as on loopback. The launcher and the dashboard reach the hub over a
  Unix socket (a path on the shared file system: no address outside the test subnet is used);
- credentials: the hub admits the run's services, its first host's agent processes and one
  username per host router (`router-<host>`), granted the union of the keys of the agent
  processes behind it; each host router admits only its own agent processes, with their own
  credentials and keys, and passes what comes from the hub (its uplink interface);
- partitions ([[attack.partition]]) are run by a thread of the launcher once the proxy has
  reported the partition's step; each start and end is an Event on the record (the
  launcher's clock, the hub's: both on this machine).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from testudo.frontend.errors import UsageError
from testudo.logformat import names
from testudo.model.errors import HostsError, MessageError
from testudo.model.hosts_config import Link
from testudo.model.messages import Cut, Event, HostCommand, LinkRate, decode
from testudo.model.scenario import Scenario
from testudo.network import hosts as hostnet
from testudo.network import netns, security

ROUTER_ROLE = "router/"  # a host's router's role name: router/wing-a


def open_network(sc: Scenario, run_id: str, subnet: str) -> hostnet.HostNet:
    """Check, sweep the leftovers of killed launchers (and say so), then build the network."""
    if not sc.hosts:
        raise UsageError(f"--hosts: {sc.path} has no [[hosts]] table")
    if not netns.can_admin():
        raise UsageError("--hosts: needs root or CAP_NET_ADMIN (network namespaces, veth "
                         "and tc); it does not fall back to loopback")  # fmt: skip
    p = hostnet.plan(run_id, sc.hosts, subnet)
    gone, stopped = netns.sweep()
    if gone:
        also = f" (and stopped {stopped} of its processes still in them)" if stopped else ""
        print(f"testudo run: removed {len(gone)} namespaces left by a launcher that is gone: "
              f"{', '.join(gone)}{also}", file=sys.stderr, flush=True)  # fmt: skip
    return hostnet.build(p)


def groups(sc: Scenario, per_process: int, external: tuple[int, ...] = ()) -> list[list[int]]:
    """The agent processes of a run on hosts: chunks of `per_process` within each host, then
    each external agent in a process of its own (on its host, behind its host's router)."""
    out = []
    for h in sc.hosts:
        ids = sorted(i for i in h.agents if i not in external)
        out += [ids[a : a + per_process] for a in range(0, len(ids), per_process)]
    return out + [[i] for i in external]


def external_hint(run, i: int) -> str:
    """How to start external agent i on its host: in its namespace, on the host's router."""
    h = host_of(run.sc, [i])
    ns = run.net.plan.namespace(h)
    cred = ""
    if run.creds is not None:
        cred = f"TESTUDO_CREDENTIALS={run.out / 'credentials'}/agent-{i}.cred "
    return (f"run {run.run_id}: external agent {i} on host {run.sc.hosts[h].name}: "
            f"{cred}ip netns exec {ns} testudo agent --connect {run.hub} --run-id {run.run_id} "
            f"--id {i}")  # fmt: skip


def host_of(sc: Scenario, group: list[int]) -> int:
    """The index of the host of an agent process."""
    return next(i for i, h in enumerate(sc.hosts) if group[0] in h.agents)


def socket_path(run_id: str) -> Path:
    """The hub's Unix socket for the launcher and the dashboard (short: sun_path is 108)."""
    return netns.OWNERS / f"{run_id}.sock"


def hub_endpoint(run, port: int) -> str:
    """Where the host routers reach the hub: tls/ with --tls-ca, else tcp/."""
    scheme = "tls" if run.cfg.tls_ca is not None else "tcp"
    return f"{scheme}/{run.net.plan.address(0)}:{port}"


def router_users(sc: Scenario) -> list[str]:
    """The usernames of the host routers (every host but the first)."""
    return [f"router-{h.name}" for h in sc.hosts[1:]]


def placement(sc: Scenario, processes: list[list[int]]) -> dict[str, int]:
    """Role -> host index for every role (each runs in a host namespace)."""
    where = {r: 0 for r in ("router", "proxy", "clock", "recorder", "dashboard")}
    for g in processes:
        where["agent/" + security.compact_ids(g)] = host_of(sc, g)
    for i, h in enumerate(sc.hosts[1:], start=1):
        where[ROUTER_ROLE + h.name] = i
    return where


def hub_args(run, port: int) -> list[str]:
    """The hub's extra flags: its test-subnet and Unix-socket endpoints, the host routers."""
    argv = ["--listen", hub_endpoint(run, port),
            "--listen", f"unixsock-stream/{socket_path(run.run_id)}"]  # fmt: skip
    if run.creds is not None:
        behind = {f"router-{h.name}": [security.agent_role(g) for g in run.processes
                                       if host_of(run.sc, g) == i]
                  for i, h in enumerate(run.sc.hosts) if i > 0}  # fmt: skip
        path = run.out / "credentials" / "routers.json"
        path.write_text(json.dumps(behind))
        argv += ["--routers", str(path)]
    return argv


def start_host_routers(run, port: int) -> None:
    """One router per host but the first, on the host's loopback, connected to the hub."""
    for i, h in enumerate(run.sc.hosts[1:], start=1):
        argv = ["router", "--listen", run.hub, "--connect", hub_endpoint(run, port),
                "--run-id", run.run_id, "--uplink", hostnet.HOST_IF]  # fmt: skip
        if run.cfg.tls_ca is not None:
            argv += ["--tls-ca", str(run.cfg.tls_ca)]
        user = None
        if run.creds is not None:
            mine = [security.agent_role(g) for g in run.processes if host_of(run.sc, g) == i]
            path = run.out / "credentials" / f"router-{h.name}.dict"
            security.write_dictionary(path, run.creds, mine)
            argv += ["--auth", str(path)]
            user = f"router-{h.name}"
        run.start(ROUTER_ROLE + h.name, argv, finite=False, user=user)


def dashboard_line(run, line: str) -> str:
    """The dashboard's URL line ("dashboard: http://127.0.0.1:PORT", its port in the first
    host's namespace) as the machine reaches it: through a forward of the launcher's."""
    port = int(line.rsplit(":", 1)[1])
    return f"dashboard: http://127.0.0.1:{run.net.forward(0, port).port}"


def start_partitions(run) -> threading.Thread | None:
    """The thread that runs the scenario's partitions as the run reaches their steps."""
    if not run.sc.partitions:
        return None
    thread = threading.Thread(target=_partitions, args=(run,), name="partitions", daemon=True)
    thread.start()
    return thread


def _partitions(run) -> None:
    todo = sorted(run.sc.partitions, key=lambda p: p.step)
    for p in todo:
        while run.done < p.step:  # the proxy's progress, read from the launcher's loop
            if run.net.closed or run.ended is not None:
                return
            time.sleep(0.005)  # polled: the launcher's loop owns run.done
        partition(run, p.host, p.ms)


def partition(run, host: str, ms: float) -> None:
    """Cut `host` off for `ms` milliseconds; its start and end go on the record."""
    run.net.set_up(host, False)
    _stamp(run, "partitioned", host)
    end = time.monotonic() + ms / 1000.0
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(left, 0.05))
    if not run.net.closed:
        run.net.set_up(host, True)
        _stamp(run, "reconnected", host)


def listen(run, session):
    """The launcher's subscriber to live host commands (`testudo attack --partition/--link`)."""

    def on_command(sample) -> None:
        try:
            cmd = decode(sample.payload.to_bytes(), HostCommand)
            if isinstance(cmd, Cut):
                threading.Thread(target=partition, args=(run, cmd.host, cmd.ms),
                                 name="partition", daemon=True).start()  # fmt: skip
            elif isinstance(cmd, LinkRate):
                old = next(h.link for h in run.sc.hosts if h.name == cmd.host)
                queue = cmd.queue_kb or (old.queue_kb if old else Link(cmd.rate_mbit).queue_kb)
                run.net.shape(cmd.host, Link(cmd.rate_mbit, queue))
        except (MessageError, HostsError, StopIteration) as exc:
            print(f"testudo run: a host command refused: {exc}", file=sys.stderr, flush=True)

    return session.declare_subscriber(names.hosts_control(run.run_id), on_command)


def _stamp(run, what: str, host: str) -> None:
    run.stamps.put(Event(what, f"host/{host}", time.time(), step=run.done + 1))
