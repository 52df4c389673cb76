"""A scenario's hosts as network namespaces joined by shaped veth links (`testudo run --hosts`).

The layout, after Mininet and CORE:

```
  testudo-R-sw:  br0 ── h0 ─────── eth0  testudo-R-0  (the first host: the hub's)  10.237.0.1
                   ├─── h1 ─────── eth0  testudo-R-1                             10.237.0.2
                   └─── h2 ─────── eth0  testudo-R-2                             10.237.0.3
```

One switch namespace holds a bridge; every host is a namespace with one veth pair to the
bridge and its own address on the one test subnet. A host's `link` shapes both directions
with a token bucket filter: its uplink on its own eth0, its downlink on the switch's h<i>.
A partition sets h<i> down, which cuts both directions; up again restores it (TCP
retransmits what was cut; docs/hosts.md measures how long that takes).

tbf's arithmetic (docs/hosts.md): tokens come at `rate` bytes per second into a bucket of
`burst` bytes; a frame of L bytes (payload + 42 bytes of UDP, IP and Ethernet headers, or
the TCP segment + 54) leaves when the bucket holds L tokens, so a backlog of W bytes behind
an empty bucket waits W / rate, and tbf drops what does not fit in its `limit` (queue_kb).

Addresses are used only inside these namespaces; nothing is added to the machine's own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress

from testudo.model.errors import HostsError
from testudo.model.hosts_config import FRAME_BYTES, Host, Link
from testudo.network import netns
from testudo.network.forward import Forward

DEFAULT_SUBNET = "10.237.0.0/24"
BURST_S = 0.002  # tbf's bucket: 2 ms of the rate, at least two full frames
HOST_IF = "eth0"  # each host's interface (in its own namespace)
# A host whose carrier went down forgets its neighbours; after the cut, what it sends waits
# for the next ARP solicitation, 1 s apart by default (measured: every packet of a host came
# back 0.5 s after the link was up again). 10 ms apart, the link is back at once.
ARP_RETRANS_MS = 10


def burst_bytes(link: Link) -> int:
    """The tbf bucket of a link: BURST_S of its rate, at least two full frames."""
    return max(2 * FRAME_BYTES, int(link.rate_bytes_s * BURST_S))


@dataclasses.dataclass(frozen=True)
class Plan:
    """The names and addresses of one run's namespaces (nothing made yet)."""

    run_id: str
    hosts: tuple[Host, ...]
    subnet: ipaddress.IPv4Network

    @property
    def switch(self) -> str:
        """The name of the switch namespace (the one with the bridge)."""
        return f"{netns.PREFIX}{self.run_id}-sw"

    def namespace(self, i: int) -> str:
        """The namespace of host i."""
        return f"{netns.PREFIX}{self.run_id}-{i}"

    def address(self, i: int) -> str:
        """Host i's address on the test subnet."""
        return str(self.subnet.network_address + 1 + i)

    def index(self, host: str) -> int:
        """The index of a host by its name."""
        for i, h in enumerate(self.hosts):
            if h.name == host:
                return i
        raise HostsError(f"--partition/--link: {host!r} is not a host of this run "
                         f"({', '.join(h.name for h in self.hosts)})")  # fmt: skip

    @property
    def all(self) -> list[str]:
        """Every namespace of the run: the switch's first, then host 0, 1, ..."""
        return [self.switch, *(self.namespace(i) for i in range(len(self.hosts)))]


def plan(run_id: str, hosts: tuple[Host, ...], subnet: str = DEFAULT_SUBNET) -> Plan:
    """The plan of a run's namespaces; checks the subnet's size.

    Args:
        run_id: the run (in every namespace's name).
        hosts: the scenario's hosts.
        subnet: the one test subnet, e.g. 10.237.0.0/24.
    """
    try:
        net = ipaddress.IPv4Network(subnet)
    except ValueError as exc:
        raise HostsError(f"--hosts-subnet: {exc}") from None
    if net.num_addresses - 2 < len(hosts):
        raise HostsError(f"--hosts-subnet: {subnet} has too few addresses for "
                         f"{len(hosts)} hosts")  # fmt: skip
    return Plan(run_id, hosts, net)


class HostNet:
    """The built namespaces of one run; `close()` deletes them (idempotent)."""

    def __init__(self, p: Plan) -> None:
        self.plan = p
        self.closed = False
        self.forwards: list[Forward] = []

    def forward(self, i: int, port: int) -> Forward:
        """Forward the machine's 127.0.0.1:port (else a free port) to host i's 127.0.0.1:port
        (the dashboard's); closed with the network."""
        f = Forward(self.plan.namespace(i), port, listen_port=port)
        self.forwards.append(f)
        return f

    def exec_prefix(self, i: int) -> list[str]:
        """The argv prefix that runs a command in host i's namespace."""
        return ["ip", "netns", "exec", self.plan.namespace(i)]

    def set_up(self, host: str, up: bool) -> None:
        """Host `host`'s link up or down (a partition)."""
        i = self.plan.index(host)
        netns.ip("-n", self.plan.switch, "link", "set", f"h{i}", "up" if up else "down")

    def shape(self, host: str, link: Link) -> None:
        """Shape host `host`'s uplink and downlink as `link` (live: tc replace)."""
        i = self.plan.index(host)
        _tbf(self.plan.namespace(i), HOST_IF, link)
        _tbf(self.plan.switch, f"h{i}", link)

    def close(self) -> None:
        """Close the forwards, delete the namespaces and the run's owner files (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for f in self.forwards:
            f.close()
        netns.delete(self.plan.all)
        (netns.OWNERS / self.plan.run_id).unlink(missing_ok=True)
        (netns.OWNERS / f"{self.plan.run_id}.sock").unlink(missing_ok=True)


def _tbf(namespace: str, dev: str, link: Link) -> None:
    netns.ip("tc", "-n", namespace, "qdisc", "replace", "dev", dev, "root", "tbf",
             "rate", f"{int(link.rate_mbit * 1e6)}bit", "burst", str(burst_bytes(link)),
             "limit", str(link.queue_bytes))  # fmt: skip


def build(p: Plan) -> HostNet:
    """Make the namespaces, veths, bridge, addresses and qdiscs of `p`.

    Refuses (HostsError, nothing made) without root / CAP_NET_ADMIN or when the subnet is in
    use; deletes what it made if a command fails.
    """
    if not netns.can_admin():
        raise HostsError("--hosts: needs root or CAP_NET_ADMIN (network namespaces, veth "
                         "and tc); it does not fall back to loopback")  # fmt: skip
    user = netns.subnet_user(p.subnet)
    if user is not None:
        raise HostsError(f"--hosts-subnet: {p.subnet} is in use ({user}); choose another")
    netns.claim(p.run_id)
    net = HostNet(p)
    try:
        _make(p)
        for h in p.hosts:
            if h.link is not None:
                net.shape(h.name, h.link)
    except BaseException:
        net.close()
        raise
    return net


def _add(namespace: str, *sysctl: str) -> None:
    """A namespace without IPv6: no link-local address, nothing outside the test subnet."""
    netns.ip("netns", "add", namespace)
    _no_ipv6(namespace, *sysctl)


def _no_ipv6(namespace: str, *sysctl: str) -> None:
    netns.ip("netns", "exec", namespace, "sysctl", "-q", "-w", "net.ipv6.conf.all.disable_ipv6=1",
             "net.ipv6.conf.default.disable_ipv6=1", *sysctl)  # fmt: skip


def _make(p: Plan) -> None:
    sw = p.switch
    _add(sw)
    netns.ip("-n", sw, "link", "set", "lo", "up")
    netns.ip("-n", sw, "link", "add", "br0", "type", "bridge")
    netns.ip("-n", sw, "link", "set", "br0", "up")
    for i in range(len(p.hosts)):
        ns = p.namespace(i)
        netns.ip("netns", "add", ns)
        netns.ip("-n", sw, "link", "add", f"h{i}", "type", "veth",
                 "peer", "name", HOST_IF, "netns", ns)  # fmt: skip
        _no_ipv6(ns, f"net.ipv4.neigh.{HOST_IF}.retrans_time_ms={ARP_RETRANS_MS}")
        netns.ip("-n", sw, "link", "set", f"h{i}", "master", "br0")
        netns.ip("-n", sw, "link", "set", f"h{i}", "up")
        netns.ip("-n", ns, "link", "set", "lo", "up")
        netns.ip("-n", ns, "addr", "add", f"{p.address(i)}/{p.subnet.prefixlen}",
                 "dev", HOST_IF)  # fmt: skip
        netns.ip("-n", ns, "link", "set", HOST_IF, "up")


@contextlib.contextmanager
def hosts_network(p: Plan):
    """`build(p)`, deleted on the way out whatever the way (an error, Ctrl-C)."""
    net = build(p)
    try:
        yield net
    finally:
        net.close()
