"""`testudo record`: the MCAP recorder of a run."""

from __future__ import annotations

from pathlib import Path

from testudo.commands.flags import EndpointList, run_role
from testudo.network.recorder import Recorder, record_until_stopped


def record(
    *,
    connect: EndpointList,
    run_id: str,
    out: Path,
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    tls_ca: Path | None = None,
    cfg: EndpointList = (),
) -> int:
    """Record every message of a run into an MCAP file until SIGTERM / Ctrl-C.

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to record.
        out: the MCAP file to write.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
    """

    def body(session, sc, life):
        rec = Recorder(session, run_id, sc, out)
        n = record_until_stopped(rec, life)
        print(f"recorded {n} messages to {out}", flush=True)
        return True

    return run_role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca)
