"""`[[hosts]]` and `[[attack.partition]]`: where each agent runs, and the links between hosts.

A scenario may place its agents on hosts. Each host is one network stack (a network namespace
under `testudo run --hosts`, a machine in a deployment) with its own Zenoh router; the first
host also runs the hub, the proxy, the clock and the recorder. A host's `link` is its uplink
and its downlink, shaped by the kernel's token bucket filter (tbf): `rate_mbit` is the token
rate, `queue_kb` the bytes tbf may hold back before it drops. Without `link` the host's veth
is not shaped.

A partition sets one host's link down for `ms` milliseconds once the run reaches step `step`.
`steps = N` gives the length in the scenario's steps instead: N x dt x 1000 ms (in lockstep no
step completes while a host is cut off, so a length in steps is one in the scenario's time).

Every check is here, at load: an agent on two hosts or on none, an unknown host in a
partition, a rate <= 0, a queue smaller than one full Ethernet frame. Each fails as one
ScenarioError line naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Annotated

from msgspec import Meta

from testudo.model.errors import ScenarioError
from testudo.model.schema import Table

FRAME_BYTES = 1514  # the largest Ethernet frame on a 1500-byte MTU: tbf's smallest queue
DEFAULT_QUEUE_KB = 32.0  # a link's tbf queue when the file gives only its rate
_HOST_NAME = re.compile(r"^[a-z][a-z0-9-]{0,15}$")


class RawLink(Table, kw_only=True):
    """The raw `link` table of a [[hosts]] entry: tbf's rate (Mbit/s) and queue (KiB)."""

    rate_mbit: float
    queue_kb: float = DEFAULT_QUEUE_KB


class RawHost(Table, kw_only=True):
    """The raw [[hosts]] table: a host's name, the agents it runs and its optional link."""

    name: str
    agents: list[int]
    link: RawLink | None = None


class RawPartition(Table, kw_only=True):
    """The raw [[attack.partition]] table: host `host`'s link down once the run reaches
    `step`, for `ms` milliseconds or `steps` steps."""

    host: str
    step: Annotated[int, Meta(ge=0)]
    ms: Annotated[float, Meta(gt=0)] | None = None
    steps: Annotated[int, Meta(ge=1)] | None = None


@dataclasses.dataclass(frozen=True)
class Link:
    """A host's uplink and downlink: tbf at `rate_mbit` Mbit/s holding up to `queue_kb` KiB."""

    rate_mbit: float
    queue_kb: float = DEFAULT_QUEUE_KB

    @property
    def rate_bytes_s(self) -> float:
        """The token rate in bytes per second."""
        return self.rate_mbit * 1e6 / 8

    @property
    def queue_bytes(self) -> int:
        """tbf's limit: the bytes it may queue."""
        return int(self.queue_kb * 1024)


@dataclasses.dataclass(frozen=True)
class Host:
    """One host of a scenario: its name, its agents, its link (None: not shaped)."""

    name: str
    agents: tuple[int, ...]
    link: Link | None = None


@dataclasses.dataclass(frozen=True)
class Partition:
    """Host `host`'s link down for `ms` milliseconds, from step `step` on."""

    host: str
    step: int
    ms: float


def build_hosts(path: str, raw: tuple[RawHost, ...], agent_ids: range) -> tuple[Host, ...]:
    """The frozen hosts of a file, every agent on exactly one of them.

    Args:
        path: the file (for messages).
        raw: the [[hosts]] tables.
        agent_ids: the scenario's agents.
    """
    if not raw:
        return ()
    hosts, where, seen = [], {}, set()
    for h, rh in enumerate(raw):
        key = f"hosts[{h}]"
        if not _HOST_NAME.match(rh.name):
            raise ScenarioError(f"{path}: {key}.name: {rh.name!r}: use 1-16 lower-case letters, "
                                "digits or '-', starting with a letter")  # fmt: skip
        if rh.name in seen:
            raise ScenarioError(f"{path}: {key}.name: host {rh.name!r} is named twice")
        seen.add(rh.name)
        for a in rh.agents:
            if a not in agent_ids:
                raise ScenarioError(f"{path}: {key}.agents: {a} is not an agent id "
                                    f"(the agents are 0..{len(agent_ids) - 1})")  # fmt: skip
            if a in where:
                raise ScenarioError(f"{path}: {key}.agents: agent {a} is on two hosts "
                                    f"({where[a]!r} and {rh.name!r})")  # fmt: skip
            where[a] = rh.name
        hosts.append(Host(rh.name, tuple(rh.agents), _link(path, f"{key}.link", rh.link)))
    missing = [a for a in agent_ids if a not in where]
    if missing:
        raise ScenarioError(f"{path}: hosts: agent(s) {missing} are on no host")
    return tuple(hosts)


def _link(path: str, key: str, raw: RawLink | None) -> Link | None:
    if raw is None:
        return None
    if not raw.rate_mbit > 0:
        raise ScenarioError(f"{path}: {key}.rate_mbit: must be positive, got {raw.rate_mbit:g}")
    link = Link(raw.rate_mbit, raw.queue_kb)
    if link.queue_bytes < FRAME_BYTES:
        raise ScenarioError(f"{path}: {key}.queue_kb: {raw.queue_kb:g} KiB is less than one "
                            f"packet ({FRAME_BYTES} bytes)")  # fmt: skip
    return link


def build_partitions(
    path: str, raw: tuple[RawPartition, ...], hosts: tuple[Host, ...], dt: float
) -> tuple[Partition, ...]:
    """The frozen partitions of a file, each on a host of its [[hosts]].

    Args:
        path: the file (for messages).
        raw: the [[attack.partition]] tables.
        hosts: the file's hosts.
        dt: the scenario's step (s): `steps = N` lasts N dt.
    """
    names = [h.name for h in hosts]
    out = []
    for i, rp in enumerate(raw):
        key = f"attack.partition[{i}]"
        if rp.host not in names:
            known = ", ".join(names) or "none: the file has no [[hosts]]"
            raise ScenarioError(f"{path}: {key}.host: {rp.host!r} is not a host ({known})")
        if rp.host == names[0]:
            raise ScenarioError(f"{path}: {key}.host: {rp.host!r} is the hub's host; a "
                                "partition cuts a host off from it")  # fmt: skip
        if (rp.ms is None) == (rp.steps is None):
            raise ScenarioError(f"{path}: {key}: give one of ms and steps")
        ms = rp.ms if rp.ms is not None else rp.steps * dt * 1000.0
        out.append(Partition(rp.host, rp.step, float(ms)))
    return tuple(out)
