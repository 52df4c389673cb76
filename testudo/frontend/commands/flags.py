"""What the subcommands share: argument types, Zenoh endpoints from flags, a role's frame.

Every role is a Zenoh client of the run's hub (`testudo router`), names its run with
`--run-id`, and takes the scenario from `--scenario FILE` (a path or a shipped scenario's
name) or, when that is omitted, from the run's scenario queryable: an agent started by hand on
another host needs only `--connect` and `--run-id`. Roles exit 0 after the last step, 1 when
stopped early.

No tyro here: a role imports this module (the commands' tyro annotations are in
testudo/frontend/commands/arg_types.py).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import zenoh

from testudo.frontend.errors import UsageError
from testudo.logformat import names
from testudo.model.scenario import Scenario
from testudo.network import security
from testudo.network.role import (
    Lifetime,
    linger_for_the_record,
    open_client,
    resolve_scenario,
    take_priority,
)
from testudo.network.session import Endpoints
from testudo.network.tls import tls_connect_config

# A repeatable flag of a role (--connect A --connect B): testudo.frontend.cli parses the roles'
# tuple
# flags as repeatable (tyro's UseAppendAction), so the roles need no tyro annotation.
Repeatable = tuple[str, ...]


def cfg_pairs(cfg: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """--cfg KEY:VALUE (zenoh-python style: VALUE is JSON5) into (key, value) pairs."""
    out = []
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key or not value:
            raise UsageError(
                f"--cfg {item!r}: expected KEY:VALUE, e.g. transport/link/tx/lease:2000"
            )
        out.append((key, value))
    return tuple(out)


def endpoints(
    connect: tuple[str, ...],
    listen: tuple[str, ...],
    mode: str = "client",
    *,
    cfg: tuple[str, ...] = (),
    tls_ca: Path | None = None,
) -> Endpoints:
    """Endpoints plus this process's credentials (TESTUDO_CREDENTIALS), --tls-ca and --cfg."""
    config = security.client_config_from_env() if mode == "client" else ()
    if tls_ca is not None:
        config += tls_connect_config(tls_ca)
    config += cfg_pairs(cfg)
    return Endpoints(connect=tuple(connect), listen=tuple(listen), mode=mode, config=config)


def run_id_flag(run_id: str) -> str:
    """--run-id, checked."""
    try:
        return names.check_run_id(run_id)
    except ValueError as exc:
        raise UsageError(f"--run-id: {exc}") from None


def processes_flag(processes: str | None) -> list[list[int]] | None:
    """--processes (process names, comma-separated: 0,1..3,4..6), checked; None: not given."""
    if processes is None:
        return None
    try:
        return names.parse_processes(processes)
    except ValueError as exc:
        raise UsageError(f"--processes: {exc}") from None


RoleBody = Callable[[zenoh.Session, Scenario, Lifetime], bool]


CONNECT_S = 60.0  # a role retries the hub this long (the launcher's own start-up deadline)


def run_role(
    connect: tuple[str, ...],
    listen: tuple[str, ...],
    run_id: str,
    scenario: Path | None,
    steps: int | None,
    seed: int | None,
    body: RoleBody,
    *,
    cfg: tuple[str, ...] = (),
    tls_ca: Path | None = None,
    linger: bool = False,
    realtime: bool = False,
) -> int:
    """Open the client session, resolve the scenario, run `body(session, sc, life)`, close.

    With `linger` (the proxy and the agents, whose last messages complete the record), a role
    that finished waits for the recorder to have them before it closes
    (testudo.network.role.linger_for_the_record). With `realtime` the scenario file is read
    in real-time mode (`testudo run FILE --realtime` of a lockstep file)."""
    run_id = run_id_flag(run_id)
    life = Lifetime()
    refused = take_priority()
    if refused:
        print(refused, file=sys.stderr, flush=True)
    # the launcher starts the roles with the hub: under load the hub may take a while to listen
    session = open_client(
        endpoints(connect, listen, cfg=cfg, tls_ca=tls_ca), timeout=CONNECT_S, life=life
    )
    try:
        sc = resolve_scenario(session, run_id, scenario, steps=steps, seed=seed, life=life,
                              realtime=realtime)  # fmt: skip
        done = body(session, sc, life)
        if done and linger:
            linger_for_the_record(session, run_id, life)
        return 0 if done else 1
    finally:
        session.close()
