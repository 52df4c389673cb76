"""Who may join a run and what each process may say: credentials, access control, TLS.

A run's router admits only sessions that present one of the run's usernames and passwords
(Zenoh's usrpwd authentication; a wrong or missing password makes the client's `zenoh.open`
fail). On the router, `access_control` with ``default_permission: "deny"`` then allows each
username exactly its own keys (names.py), matched on the messages the router receives from
that session (``ingress``) and sends to it (``egress``):

- the principal is the agent process: ``agent-<P>``, P its process name (names.process_name:
  ``agent-3``, or ``agent-1..40-45`` for a process hosting several agents), puts only its
  own batches names.packets(run, P) and names.states(run, P), holds its agents' liveliness
  tokens names.alive(run, "agent/<i>"), subscribes only to its own inbox batches
  names.inboxes(run, P), the clock tick, the live attack commands (a Stall is the agent
  process's to apply) and the scenario (which it may also query), puts in real time its
  agents' fates, step timings and applied Stalls (names.packet_fate, agent_step, applied
  of "agent/<i>"), and watches the run's tokens (the proxy's and the hub's:
  network/reconnect.py). That a batch holds only packets of P's own agents is the proxy's
  check (network/guard.py, not_hosted);
- ``proxy`` alone puts inbox batches and on proxy/* (it watches the run's tokens);
  ``clock`` alone on clock/*; ``dashboard`` and ``cli`` alone on control/*; ``launcher`` on
  events and serves the scenario; ``recorder`` reads everything and publishes nothing but
  its liveliness token.

A denied message vanishes silently for its sender. The router records it only in its log,
at TRACE level of the access-control module (ACL_LOG); :func:`acl_denials` parses those lines.

Secrets never appear on a command line (``ps`` shows it): the router gets a dictionary file,
each child the path of its own credentials file (mode 0600) in the environment variable
CREDENTIALS_ENV, read back by :func:`client_config_from_env`.

TLS across machines, the certificates and their config fragments, is network/tls.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from testudo.logformat import names
from testudo.model.errors import EndpointError

CREDENTIALS_ENV = "TESTUDO_CREDENTIALS"
SERVICE_ROLES = ("proxy", "clock", "recorder", "dashboard", "cli", "launcher")
ALL_MESSAGES = [  # every message kind of Zenoh's access control: a host router's uplink
    "put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]  # fmt: skip
# RUST_LOG filter under which the router logs every denied message and every refused login.
ACL_LOG = (
    "zenoh::net::routing::interceptor::access_control=trace,"
    "zenoh_transport::unicast::establishment=debug"
)
# agent-3; agent-1-2-5 or, with runs, agent-1..40-45 for a packed process (short for any N)
_AGENT = re.compile(r"^agent-(\d+(?:\.\.\d+)?(?:-\d+(?:\.\.\d+)?)*)$")
# a host's router under `testudo run --hosts` (router-wing-a): the hub grants it the union of
# its agent processes' keys (access_control's `routers`)
_ROUTER = re.compile(r"^router-[a-z][a-z0-9-]{0,15}$")
Fragment = tuple[tuple[str, str], ...]  # (key, json5 value) pairs for Endpoints.config


# --- credentials ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Credentials:
    """A run's usernames and passwords, and where they are written."""

    dictionary_file: Path  # "user:password" lines, read by the router only
    passwords: Mapping[str, str] = dataclasses.field(repr=False)  # role -> password
    files: Mapping[str, Path]  # role -> its own "user:password" file

    @property
    def roles(self) -> tuple[str, ...]:
        """The roles that have a password, in the file's order."""
        return tuple(self.passwords)

    def client_config(self, role: str) -> Fragment:
        """Config fragment with `role`'s user and password (for a session in this process)."""
        if role not in self.passwords:
            raise EndpointError(f"role {role!r} has no credentials in this run")
        return _user_fragment(role, self.passwords[role])

    def env(self, role: str) -> dict[str, str]:
        """Environment for a child process of `role`: the path of its credentials file."""
        if role not in self.files:
            raise EndpointError(f"role {role!r} has no credentials in this run")
        return {CREDENTIALS_ENV: str(self.files[role])}


def compact_ids(ids: Iterable[int]) -> str:
    """Agent ids as runs: [1, 2, 3, 7] -> "1..3-7": the process's name (names.process_name)."""
    return names.process_name(ids)


def role_ids(role: str) -> list[int]:
    """The agent ids of an agent username (inverse of agent_role); [] for a service."""
    m = _AGENT.match(role)
    return names.process_ids(m.group(1)) if m else []


def agent_role(ids: Iterable[int]) -> str:
    """The username of an agent process hosting `ids`: agent-3, agent-1..3 (packed)."""
    return "agent-" + compact_ids(ids)


def check_role(role: str) -> str:
    """The role, checked: agent-<i>, router-<host> or one of SERVICE_ROLES.

    Args:
        role: the role's name.

    Raises:
        ValueError: for any other name.
    """
    if role in SERVICE_ROLES or _AGENT.match(role) or _ROUTER.match(role):
        return role
    raise ValueError(f"role {role!r}: use agent-<i>, router-<host> or one of "
                     f"{', '.join(SERVICE_ROLES)}")  # fmt: skip


def _write_private(path: Path, text: str) -> None:
    # Created 0600 from the start: the secret is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(path, 0o600)  # O_CREAT keeps the mode of an existing file


def make_credentials(run_dir: str | Path, roles: Iterable[str]) -> Credentials:
    """One random password per role, written to `run_dir`/credentials/ (0700, files 0600).

    Args:
        run_dir: the run's directory.
        roles: usernames, e.g. "agent-3", "proxy", "clock", "recorder", "dashboard", "cli",
            "launcher".
    """
    roles = [check_role(r) for r in roles]
    if len(set(roles)) != len(roles) or not roles:
        raise ValueError(f"roles {roles}: give each role once, at least one")
    d = Path(run_dir) / "credentials"
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    passwords = {r: secrets.token_urlsafe(24) for r in roles}  # [A-Za-z0-9_-]: no ':'
    files = {}
    for r, pw in passwords.items():
        files[r] = d / f"{r}.cred"
        _write_private(files[r], f"{r}:{pw}\n")
    dictionary = d / "router.dict"
    _write_private(dictionary, "".join(f"{r}:{pw}\n" for r, pw in passwords.items()))
    return Credentials(dictionary, passwords, files)


def load_dictionary(path: str | Path) -> Credentials:
    """The credentials of a router dictionary file ("user:password" lines), for the router."""
    try:
        lines = Path(path).read_text(encoding="utf-8").split()
    except OSError as exc:
        raise EndpointError(f"--auth {path}: cannot read: {exc.strerror}") from None
    passwords = {}
    for line in lines:
        user, sep, password = line.partition(":")
        try:
            check_role(user)
        except ValueError as exc:
            raise EndpointError(f"--auth {path}: {exc}") from None
        if not sep or not password:
            raise EndpointError(f"--auth {path}: expected user:password lines")
        passwords[user] = password
    if not passwords:
        raise EndpointError(f"--auth {path}: no users")
    return Credentials(Path(path), passwords, {})


def _user_fragment(user: str, password: str) -> Fragment:
    return (
        ("transport/auth/usrpwd/user", json.dumps(user)),
        ("transport/auth/usrpwd/password", json.dumps(password)),
    )


def client_config_from_file(path: str | Path) -> Fragment:
    """Config fragment from a credentials file ("user:password")."""
    try:
        user, sep, password = Path(path).read_text(encoding="utf-8").strip().partition(":")
    except OSError as exc:
        raise EndpointError(f"{CREDENTIALS_ENV}={path}: cannot read: {exc.strerror}") from None
    if not sep or not user or not password:
        raise EndpointError(f"{CREDENTIALS_ENV}={path}: expected one line user:password")
    return _user_fragment(user, password)


def client_config_from_env(environ: Mapping[str, str] | None = None) -> Fragment:
    """The fragment named by CREDENTIALS_ENV, or () when the variable is unset (open runs)."""
    path = (os.environ if environ is None else environ).get(CREDENTIALS_ENV)
    return client_config_from_file(path) if path else ()


# --- access control ---------------------------------------------------------------------------


Grant = tuple[str, list[str], list[str], list[str]]  # (what, messages, flows, key expressions)


def _grants(run_id: str, role: str) -> list[Grant]:
    """(what, messages, flows, key expressions) the router allows `role`: its liveliness
    token and the scenario query for every role, then what it publishes and subscribes to and
    the run's tokens it watches (:func:`_role_keys`), then, for the launcher, the scenario it
    serves."""
    g = _session_grants(run_id, role)
    keys = _role_keys(run_id, role)
    if keys is None:
        return g
    publish, subscribe = keys
    if publish:
        g += _publish(run_id, publish)
    g += _subscribe(subscribe) + _watch(run_id)
    if role == "launcher":
        scenario = [names.scenario_key(run_id)]
        g.append(("serve", ["declare_queryable", "reply"], ["ingress"], scenario))
        g.append(("serve-query", ["query"], ["egress"], scenario))
    return g


def _session_grants(run_id: str, role: str) -> list[Grant]:
    """Every role's: its own liveliness tokens, and fetching the scenario."""
    ids = role_ids(role)
    if _AGENT.match(role):
        mine = [names.alive(run_id, f"agent/{i}") for i in ids]
    else:
        mine = [names.alive(run_id, role)]
    if role == "recorder":  # and its word that the record holds the last step
        mine.append(names.alive(run_id, names.RECORD_COMPLETE))
    scenario = [names.scenario_key(run_id)]
    return [
        ("token", ["liveliness_token"], ["ingress"], mine),
        # Fetching the scenario: a query out, replies back; also a subscription to it.
        ("scenario-query", ["query"], ["ingress"], scenario),
        ("scenario-reply", ["reply"], ["egress"], scenario),
    ]


def _publish(run_id: str, keys: list[str]) -> list[Grant]:
    # The router tells a publisher of the run's subscribers (matching, write filtering);
    # a subscription may be wider than the keys (recorder: run/**), hence everything.
    return [
        ("publish", ["put"], ["ingress"], keys),
        ("publish-interest", ["declare_subscriber"], ["egress"], [names.name(run_id, "**")]),
    ]


def _subscribe(keys: list[str]) -> list[Grant]:
    return [
        ("subscribe", ["declare_subscriber"], ["ingress"], keys),
        ("receive", ["put"], ["egress"], keys),
    ]


def _watch(run_id: str) -> list[Grant]:
    """The run's liveliness tokens, watched: every role with keys of its own does (an agent:
    a restarted proxy or hub, resend, network/reconnect.py; the proxy: a dead agent is not
    waited for, the hub's return)."""
    keys = [names.alive(run_id, "**")]
    msgs = ["declare_liveliness_subscriber", "liveliness_query"]
    return [
        ("watch", msgs, ["ingress"], keys),
        ("watch-tokens", ["liveliness_token", "reply"], ["egress"], keys),
    ]


def _role_keys(run_id: str, role: str) -> tuple[list[str], list[str]] | None:
    """(the keys `role` publishes on, those it subscribes to); None for a role with neither
    (a host router, granted its agents' keys by access_control)."""
    everything = [names.name(run_id, "**")]
    scenario = [names.scenario_key(run_id)]
    ids = role_ids(role)
    if _AGENT.match(role):
        process = names.process_name(ids)  # canonical: as the agent host names itself
        # real time: each hosted agent's fates, step timings and applied Stall commands
        timing = [
            k
            for i in ids
            for k in (
                names.packet_fate(run_id, i),
                names.agent_step(run_id, i),
                names.applied(run_id, f"agent/{i}"),
            )
        ]
        return (
            [names.packets(run_id, process), names.states(run_id, process), *timing],
            [
                names.inboxes(run_id, process),
                names.clock_tick(run_id),
                names.attack_control(run_id),
                *scenario,
            ],
        )
    if role == "proxy":
        return (
            [names.inboxes(run_id, "*"), names.name(run_id, "proxy", "**")],
            [
                names.packets(run_id, "*"),
                names.states(run_id, "*"),  # a plug-in attacker that sees "truth" (real time)
                names.attack_control(run_id),
                names.clock_tick(run_id),
                *scenario,
            ],
        )
    return {
        "clock": (
            [names.name(run_id, "clock", "**")],
            [names.clock_control(run_id), names.proxy_step(run_id), *scenario],
        ),
        "dashboard": ([names.name(run_id, "control", "**")], everything),
        "cli": ([names.name(run_id, "control", "**")], everything),
        "recorder": ([], everything),
        "launcher": ([names.events(run_id)], everything),
    }.get(role)


def access_control(
    run_id: str,
    roles: Iterable[str],
    *,
    routers: Mapping[str, tuple[str, ...]] | None = None,
    uplink: str | None = None,
) -> dict[str, Any]:
    """The router's `access_control` config: deny by default, each role its own keys.

    Args:
        run_id: the run.
        roles: the usernames it admits.
        routers: a host router's username -> the agent processes behind it (the hub of
            `run --hosts`): the router is granted the union of their keys.
        uplink: a host router's interface towards the hub: everything of the run passes it
            (the hub's side checks it), where the host's own processes are checked here.
    """
    names.check_run_id(run_id)
    routers = routers or {}
    rules, subjects, policies = [], [], []
    for role in map(check_role, roles):
        ids = []
        behind = routers.get(role, ()) if _ROUTER.match(role) else (role,)
        grants = [g for r in behind for g in _grants(run_id, check_role(r))]
        if _ROUTER.match(role):  # where the scenario is served: an agent behind it may ask
            scenario = [names.scenario_key(run_id)]
            grants.append(("scenario-served", ["declare_queryable"], ["egress"], scenario))
        for n, (what, messages, flows, keys) in enumerate(grants):
            rid = f"{role}/{n}-{what}"
            rules.append(
                {
                    "id": rid,
                    "permission": "allow",
                    "messages": messages,
                    "flows": flows,
                    "key_exprs": keys,
                }
            )
            ids.append(rid)
        subjects.append({"id": role, "usernames": [role]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    if uplink is not None:
        rules.append(
            {
                "id": "uplink/all",
                "permission": "allow",
                "messages": ALL_MESSAGES,
                "flows": ["ingress", "egress"],
                "key_exprs": [names.name(run_id, "**")],
            }
        )
        subjects.append({"id": "uplink", "interfaces": [uplink]})
        policies.append({"id": "uplink", "rules": ["uplink/all"], "subjects": ["uplink"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(
    creds: Credentials,
    run_id: str,
    *,
    routers: Mapping[str, tuple[str, ...]] | None = None,
    uplink: str | None = None,
) -> Fragment:
    """Config fragment for the run's router: the password dictionary and the ACL
    (`routers` and `uplink` as in :func:`access_control`)."""
    acl = access_control(run_id, creds.roles, routers=routers, uplink=uplink)
    return (
        ("transport/auth/usrpwd/dictionary_file", json.dumps(str(creds.dictionary_file))),
        ("access_control", json.dumps(acl)),
    )


def write_dictionary(path: Path, creds: Credentials, roles: Iterable[str]) -> Path:
    """A router dictionary file (0600) with only `roles`' lines (a host router's own)."""
    _write_private(path, "".join(f"{r}:{creds.passwords[r]}\n" for r in roles))
    return path


@dataclasses.dataclass(frozen=True)
class Denial:
    """One message the router's ACL refused (from its log, see ACL_LOG)."""

    username: str
    message: str  # as zenoh logs it: "Put", "Declare/Undeclare Subscriber", ...
    flow: str  # "ingress" or "egress"
    key: str


_DENIAL = re.compile(
    r"Username\((?P<user>[^)]*)\)\S* is unauthorized to (?P<msg>.+?) "
    r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_REFUSED = re.compile(
    r"UsrPwd extension - Recv \w+\. (?P<why>Invalid user|Invalid password|"
    r"Expected extension)"
)


def acl_denials(log_text: str) -> list[Denial]:
    """The ACL denials in a router's log (ANSI colours allowed)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", log_text)
    return [Denial(m["user"], m["msg"], m["flow"], m["key"]) for m in _DENIAL.finditer(text)]


def refused_logins(log_text: str) -> list[str]:
    """Why the router refused sessions: "Invalid user", "Invalid password" or
    "Expected extension" (a client without credentials), one entry per attempt."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", log_text)
    return [m["why"] for m in _REFUSED.finditer(text)]
