"""Network namespaces through the `ip` and `tc` commands (iproute2), and their clean-up.

Every namespace testudo makes is named PREFIX + the run id + a suffix, and the launcher that
made it leaves an owner file in OWNERS (its pid and that process's start time). A launcher
killed with SIGKILL cannot delete its namespaces; :func:`sweep`, called before any new one
is made, stops what still runs in every testudo namespace whose owner is gone, deletes the
namespace, and returns their names so that the caller can say so. Namespaces of a launcher
that still runs are left alone.

The kernel here has no `netem`; `tbf` and `htb` work (docs/hosts.md). Nothing in this module
touches an interface, an address or a route of the machine's own (root) namespace.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import signal
import subprocess
import time
from pathlib import Path

from testudo.model.errors import HostsError

PREFIX = "testudo-"
OWNERS = Path("/run/testudo-netns")  # one file per run: "pid starttime"
CAP_NET_ADMIN = 12  # the capability's bit in /proc/self/status CapEff
IP_TIMEOUT_S = 10.0
STOP_S = 3.0  # the sweep's SIGTERM -> SIGKILL deadline for what a killed launcher left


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


def _stat(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None


def _start_time(pid: int) -> str | None:
    stat = _stat(pid)
    return None if stat is None else stat.rsplit(")", 1)[1].split()[19]  # field 22: starttime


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


def pids(namespace: str) -> list[int]:
    """The processes in a namespace (`ip netns pids`)."""
    return [int(p) for p in ip("netns", "pids", namespace, check=False).split() if p.isdigit()]


def stop_inside(names: list[str], deadline_s: float = STOP_S) -> int:
    """SIGTERM every process in these namespaces, SIGKILL what is left after `deadline_s`;
    how many there were. (A namespace lives on, unnamed, while a process is in it.)"""
    inside = [p for n in names for p in pids(n)]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in inside:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, sig)
        deadline = time.monotonic() + deadline_s
        while sig == signal.SIGTERM and any(_alive(p) for p in inside):
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)  # polled: they are not our children
    return len(inside)


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat.rsplit(")", 1)[1].split()[0] != "Z"


def delete(names: list[str]) -> None:
    """Delete these namespaces (their veths go with them); a missing one is no error."""
    for n in names:
        ip("netns", "delete", n, check=False)


def sweep() -> tuple[list[str], int]:
    """Delete the namespaces of testudo launchers that are gone, after stopping what still
    runs in them (the roles of a killed launcher exit by themselves; this is the backstop);
    their names, and how many processes were stopped."""
    left = [n for n in namespaces() if (rid := run_of(n)) is not None and not _owner_alive(rid)]
    stopped = stop_inside(left)
    delete(left)
    for rid in {run_of(n) for n in left}:
        (OWNERS / str(rid)).unlink(missing_ok=True)
        (OWNERS / f"{rid}.sock").unlink(missing_ok=True)  # the killed hub's Unix socket
    return sorted(left), stopped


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
