"""One naming scheme for everything: Zenoh keys, MCAP topics and dashboard nodes.

`name(run_id, "agent", 3, "state")` -> "testudo/<run_id>/agent/3/state" is agent 3's MCAP
topic; on the wire an agent process puts one batch per stream, `states(run_id, "1..3")` ->
"testudo/<run_id>/process/1..3/states", which the recorder splits back onto the agents'
topics; `node("agent", 3)` -> "/agent/3" is the dashboard's scene node. Nothing else in
testudo builds these strings.
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Iterable
from typing import Any

from testudo.model import messages

PREFIX = "testudo"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


# The recorder's liveliness role once the last step's messages are all in its file: the
# proxy and the agents close their sessions after it (testudo.network.role).
RECORD_COMPLETE = "record-complete"


def new_run_id() -> str:
    """A fresh run id: every run gets its own key prefix, so runs never see each other."""
    return secrets.token_hex(4)


def check_run_id(run_id: str) -> str:
    """The run id, checked: 1-64 letters, digits, '-' or '_' (a key segment).

    Args:
        run_id: the run id.

    Raises:
        ValueError: for any other run id.
    """
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r}: use 1-64 letters, digits, '-' or '_'")
    return run_id


def name(run_id: str, *parts: object) -> str:
    """The key / topic of one stream of one run."""
    return "/".join((PREFIX, run_id, *(str(p) for p in parts)))


def node(*parts: object) -> str:
    """The dashboard scene node of a thing (the same parts, without the run prefix)."""
    return "/" + "/".join(str(p) for p in parts)


# A process of agents is named by its agent ids as runs: [3] -> "3", [1, 2, 3, 7] -> "1..3-7".
_PROCESS = re.compile(r"^\d+(?:\.\.\d+)?(?:-\d+(?:\.\.\d+)?)*$")


def process_name(ids: Iterable[int]) -> str:
    """The name of the agent process hosting `ids` (short for any N: "1..40-45")."""
    out: list[str] = []
    ordered = sorted(set(ids))
    start = prev = None
    for i in [*ordered, None]:
        if start is not None and (i is None or i != prev + 1):
            out.append(str(start) if start == prev else f"{start}..{prev}")
            start = None
        if i is not None and start is None:
            start = i
        prev = i
    return "-".join(out)


def process_ids(process: str) -> list[int]:
    """The agent ids of a process name (inverse of process_name); ValueError for a bad one."""
    if not _PROCESS.match(process):
        raise ValueError(f"{process!r} is not a process name (agent ids such as 1..3-7)")
    ids: list[int] = []
    for part in process.split("-"):
        lo, _, hi = part.partition("..")
        ids.extend(range(int(lo), int(hi or lo) + 1))
    return ids


def processes_arg(groups: Iterable[Iterable[int]]) -> str:
    """The `--processes` value of an assignment: the process names, comma-separated."""
    return ",".join(process_name(g) for g in groups)


def parse_processes(arg: str) -> list[list[int]]:
    """An assignment from its `--processes` value; ValueError naming a bad process name."""
    return [process_ids(p) for p in arg.split(",")]


# The wire: one message per process, stream and step (testudo.model.messages' batches). An agent
# process puts only its packets and states; only the proxy puts inboxes.
def packets(run_id: str, process: str) -> str:
    """The packet batches of one agent process (testudo.model.messages.PacketBatch)."""
    return name(run_id, "process", process, "packets")


def states(run_id: str, process: str) -> str:
    """The state batches of one agent process (testudo.model.messages.StateBatch)."""
    return name(run_id, "process", process, "states")


def inboxes(run_id: str, process: str) -> str:
    """The proxy's inbox batches to one agent process (testudo.model.messages.InboxBatch)."""
    return name(run_id, "process", process, "inboxes")


# The record: one MCAP channel per agent and stream, split from the batches by the recorder.
def packet(run_id: str, agent: int) -> str:
    """Agent `agent`'s packet topic, testudo/<run_id>/agent/<agent>/packet."""
    return name(run_id, "agent", agent, "packet")


def inbox(run_id: str, agent: int) -> str:
    """Agent `agent`'s inbox topic, testudo/<run_id>/agent/<agent>/inbox."""
    return name(run_id, "agent", agent, "inbox")


def state(run_id: str, agent: int) -> str:
    """Agent `agent`'s state topic, testudo/<run_id>/agent/<agent>/state."""
    return name(run_id, "agent", agent, "state")


def packet_fate(run_id: str, receiver: int) -> str:
    """Real time: the fate of every packet to `receiver` (testudo.model.messages.PacketFate)."""
    return name(run_id, "agent", receiver, "fate")


def agent_step(run_id: str, agent: int) -> str:
    """Real time: each step of `agent` in time (testudo.model.messages.AgentStep)."""
    return name(run_id, "agent", agent, "timing")


def proxy_step(run_id: str) -> str:
    """The proxy's step record topic, testudo/<run_id>/proxy/step."""
    return name(run_id, "proxy", "step")


def attacker_sight(run_id: str) -> str:
    """Real time: what the plug-in attackers saw at each step (messages.AttackerSight)."""
    return name(run_id, "proxy", "sight")


def attack_control(run_id: str) -> str:
    """Live attack commands (dashboard, `testudo attack`) to the proxy."""
    return name(run_id, "control", "attack")


def hosts_control(run_id: str) -> str:
    """Live partitions and link rates (`testudo attack --partition/--link`) to the launcher
    of a `run --hosts`."""
    return name(run_id, "control", "hosts")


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


# Channels the recorder derives from the streams for Foxglove / Lichtblick (foxglove.py):
# fixed topics, outside the run's key space (never on Zenoh), so that the layout shipped in
# docs/foxglove-layout.json finds them in every run's file.
SCENE_TOPIC = "/testudo/scene"  # foxglove.SceneUpdate: the formation in the leader's frame
FORMATION_TOPIC = "/testudo/formation"  # testudo.Formation: errors and attack state per step
DERIVED_TOPICS = (SCENE_TOPIC, FORMATION_TOPIC)


# The message type of each stream, by the last part of its key (testudo.model.messages).
_TYPES: dict[str, Any] = {
    "packet": messages.Packet,
    "inbox": messages.Inbox,
    "state": messages.State,
    "fate": messages.PacketFate,
    "timing": messages.AgentStep,
    "packets": messages.PacketBatch,
    "states": messages.StateBatch,
    "inboxes": messages.InboxBatch,
    "step": messages.ProxyStep,
    "sight": messages.AttackerSight,
    "tick": messages.Tick,
    "applied": messages.Applied,
    "events": messages.Event,
    "rejected": messages.Rejected,
    "summary": messages.ProxySummary,
    "attack": messages.AttackCommand,
    "clock": messages.ClockCommand,
    "hosts": messages.HostCommand,
}


# A batch stream (last part of its key) -> the per-agent stream its messages are recorded on.
SPLIT = {"packets": "packet", "states": "state", "inboxes": "inbox"}


def message_type(key: str) -> Any:
    """The testudo.model.messages type of the messages on `key`, or None for a key of no stream."""
    return _TYPES.get(key.rsplit("/", 1)[-1])
