"""One naming scheme for everything: Zenoh keys, MCAP topics and dashboard nodes.

`name(run_id, "agent", 3, "state")` -> "testudo/<run_id>/agent/3/state" is the Zenoh key and
the MCAP topic; `node("agent", 3)` -> "/agent/3" is the dashboard's scene node. Nothing else
in testudo builds these strings.
"""

from __future__ import annotations

import re
import secrets
from typing import Any

from testudo import messages

PREFIX = "testudo"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def new_run_id() -> str:
    """A fresh run id: every run gets its own key prefix, so runs never see each other."""
    return secrets.token_hex(4)


def check_run_id(run_id: str) -> str:
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r}: use 1-64 letters, digits, '-' or '_'")
    return run_id


def name(run_id: str, *parts: object) -> str:
    """The key / topic of one stream of one run."""
    return "/".join((PREFIX, run_id, *(str(p) for p in parts)))


def node(*parts: object) -> str:
    """The dashboard scene node of a thing (the same parts, without the run prefix)."""
    return "/" + "/".join(str(p) for p in parts)


# The streams of a run. Agents publish only packet and state; only the proxy publishes inbox.
def packet(run_id: str, agent: int) -> str:
    return name(run_id, "agent", agent, "packet")


def inbox(run_id: str, agent: int) -> str:
    return name(run_id, "agent", agent, "inbox")


def state(run_id: str, agent: int) -> str:
    return name(run_id, "agent", agent, "state")


def packet_fate(run_id: str, receiver: int) -> str:
    """Real time: the fate of every packet to `receiver` (testudo.messages.PacketFate)."""
    return name(run_id, "agent", receiver, "fate")


def agent_step(run_id: str, agent: int) -> str:
    """Real time: each step of `agent` in time (testudo.messages.AgentStep)."""
    return name(run_id, "agent", agent, "timing")


def proxy_step(run_id: str) -> str:
    return name(run_id, "proxy", "step")


def attack_control(run_id: str) -> str:
    """Live attack commands (dashboard, `testudo attack`) to the proxy."""
    return name(run_id, "control", "attack")


def clock_control(run_id: str) -> str:
    """Pause / resume / step / pace commands to the clock."""
    return name(run_id, "control", "clock")


def applied(run_id: str, role: str) -> str:
    """Commands as `role` applied them, with the step they took effect at."""
    return name(run_id, role, "applied")


def clock_tick(run_id: str) -> str:
    """The clock's permission: agents may run every step up to the published one."""
    return name(run_id, "clock", "tick")


def scenario_key(run_id: str) -> str:
    """A queryable serving the scenario text, for processes started on other hosts."""
    return name(run_id, "scenario")


def alive(run_id: str, role: str) -> str:
    """Liveliness token of a process: "agent/3", "proxy", "clock", "recorder", ..."""
    return name(run_id, "alive", role)


def events(run_id: str) -> str:
    """Process lifecycle events (started, stopped, died, restarted) from the launcher."""
    return name(run_id, "events")


def parse(key: str) -> tuple[str, tuple[str, ...]]:
    """Split a key into (run_id, parts); raises ValueError for a key outside testudo's scheme."""
    bits = key.split("/")
    if len(bits) < 3 or bits[0] != PREFIX:
        raise ValueError(f"{key!r} is not a testudo key")
    return bits[1], tuple(bits[2:])


def proxy_summary(run_id: str) -> str:
    """The proxy's end-of-run report: per receiver nominal / effective / measured attack rate."""
    return name(run_id, "proxy", "summary")


def rejected(run_id: str) -> str:
    """Payloads the proxy refused (network/guard codes), one record each with key and step."""
    return name(run_id, "proxy", "rejected")


# Channels the recorder derives from the streams for Foxglove / Lichtblick (network/foxglove):
# fixed topics, outside the run's key space (never on Zenoh), so that the layout shipped in
# docs/foxglove-layout.json finds them in every run's file.
SCENE_TOPIC = "/testudo/scene"  # foxglove.SceneUpdate: the formation in the leader's frame
FORMATION_TOPIC = "/testudo/formation"  # testudo.Formation: errors and attack state per step
DERIVED_TOPICS = (SCENE_TOPIC, FORMATION_TOPIC)


# The message type of each stream, by the last part of its key (testudo.messages).
_TYPES: dict[str, Any] = {
    "packet": messages.Packet,
    "inbox": messages.Inbox,
    "state": messages.State,
    "fate": messages.PacketFate,
    "timing": messages.AgentStep,
    "step": messages.ProxyStep,
    "tick": messages.Tick,
    "applied": messages.Applied,
    "events": messages.Event,
    "rejected": messages.Rejected,
    "summary": messages.ProxySummary,
    "attack": messages.AttackCommand,
    "clock": messages.ClockCommand,
}


def message_type(key: str) -> Any:
    """The testudo.messages type of the messages on `key`, or None for a key of no stream."""
    return _TYPES.get(key.rsplit("/", 1)[-1])
