"""Network namespaces through the `ip` and `tc` commands (iproute2), and their clean-up.

Every namespace testudo makes is named PREFIX + the run id + a suffix, and the launcher that
made it leaves an owner file in OWNERS (its pid and that process's start time). A launcher
killed with SIGKILL cannot delete its namespaces; :func:`sweep`, called before any new one
is made, deletes every testudo namespace whose owner is gone, and returns their names so
that the caller can say so. Namespaces of a launcher that still runs are left alone.

The kernel here has no `netem`; `tbf` and `htb` work (docs/hosts.md). Nothing in this module
touches an interface, an address or a route of the machine's own (root) namespace.
"""

from __future__ import annotations

import ipaddress
import json
import os
import subprocess
from pathlib import Path

from testudo.model.errors import HostsError

PREFIX = "testudo-"
OWNERS = Path("/run/testudo-netns")  # one file per run: "pid starttime"
CAP_NET_ADMIN = 12  # the capability's bit in /proc/self/status CapEff
IP_TIMEOUT_S = 10.0


def ip(*args: str, check: bool = True) -> str:
    """Run `ip ARGS` (or `tc ARGS` when args[0] == "tc"); its stdout.

    Raises:
        HostsError: the command failed (with its last line of stderr), or iproute2 is missing.
    """
    argv = list(args) if args[0] == "tc" else ["ip", *args]
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except FileNotFoundError:
        raise HostsError("--hosts: the `ip` command (iproute2) is not installed") from None
    if check and done.returncode != 0:
        why = (done.stderr.strip().splitlines() or ["?"])[-1]
        raise HostsError(f"--hosts: `{' '.join(argv)}` failed: {why}")
    return done.stdout


def can_admin() -> bool:
    """Whether this process may make namespaces and qdiscs (root, or CAP_NET_ADMIN)."""
    if os.geteuid() == 0:
        return True
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> CAP_NET_ADMIN & 1)
    except OSError:
        pass
    return False


def namespaces() -> list[str]:
    """The names of every network namespace `ip netns` knows."""
    text = ip("-j", "netns", "list", check=False).strip()
    return [n["name"] for n in json.loads(text)] if text else []


def _start_time(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # field 22: starttime, after "pid (comm)"


def claim(run_id: str) -> Path:
    """Write this process's owner file for the namespaces of `run_id`."""
    OWNERS.mkdir(parents=True, exist_ok=True)
    path = OWNERS / run_id
    path.write_text(f"{os.getpid()} {_start_time(os.getpid())}\n")
    return path


def _owner_alive(run_id: str) -> bool:
    try:
        pid_s, start = (OWNERS / run_id).read_text().split()
    except (OSError, ValueError):
        return False
    return _start_time(int(pid_s)) == start


def run_of(namespace: str) -> str | None:
    """The run id of a testudo namespace (PREFIX + run id + "-" + suffix), else None."""
    if not namespace.startswith(PREFIX) or "-" not in namespace[len(PREFIX) :]:
        return None
    return namespace[len(PREFIX) :].rsplit("-", 1)[0]


def delete(names: list[str]) -> None:
    """Delete these namespaces (their veths go with them); a missing one is no error."""
    for n in names:
        ip("netns", "delete", n, check=False)


def sweep() -> list[str]:
    """Delete the namespaces of testudo launchers that are gone; their names."""
    left = [n for n in namespaces() if (rid := run_of(n)) is not None and not _owner_alive(rid)]
    delete(left)
    for rid in {run_of(n) for n in left}:
        (OWNERS / str(rid)).unlink(missing_ok=True)
        (OWNERS / f"{rid}.sock").unlink(missing_ok=True)  # the killed hub's Unix socket
    return sorted(left)


def _addresses(namespace: str | None) -> list[ipaddress.IPv4Interface]:
    where = ["-n", namespace] if namespace else []
    text = ip(*where, "-j", "addr", "show", check=False).strip()
    out = []
    for link in json.loads(text) if text else []:
        for a in link.get("addr_info", []):
            if a.get("family") == "inet":
                out.append(ipaddress.IPv4Interface(f"{a['local']}/{a['prefixlen']}"))
    return out


def _routes(namespace: str | None) -> list[ipaddress.IPv4Network]:
    where = ["-n", namespace] if namespace else []
    text = ip(*where, "-j", "-4", "route", "show", check=False).strip()
    nets = []
    for r in json.loads(text) if text else []:
        if r.get("dst") not in (None, "default"):
            nets.append(ipaddress.IPv4Network(r["dst"], strict=False))
    return nets


def subnet_user(subnet: ipaddress.IPv4Network) -> str | None:
    """Who uses an address or a route that overlaps `subnet` on this machine (the root
    namespace or any other), or None when it is free. Read only."""
    for ns in (None, *namespaces()):
        where = f"namespace {ns}" if ns else "this machine's own network"
        for a in _addresses(ns):
            if a.network.overlaps(subnet):
                return f"{where} has {a}"
        for net in _routes(ns):
            if net.overlaps(subnet):
                return f"{where} routes {net}"
    return None
