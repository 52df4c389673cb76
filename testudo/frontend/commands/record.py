"""`testudo record`: the MCAP recorder of a run."""

from __future__ import annotations

from pathlib import Path

from testudo.frontend.commands.flags import Repeatable, processes_flag, run_role
from testudo.frontend.errors import UsageError
from testudo.network.recorder import Recorder, record_until_stopped


def record(
    *,
    connect: Repeatable,
    run_id: str,
    out: Path,
    listen: Repeatable = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    tls_ca: Path | None = None,
    cfg: Repeatable = (),
    segment_mib: int = 0,
    precision_horizon: int | None = None,
    processes: str | None = None,
    realtime: bool = False,
    speed: float = 1.0,
) -> int:
    """Record every message of a run into an MCAP file (and its Foxglove channels) until
    the run ends, SIGTERM or Ctrl-C; segment files with --segment-mib.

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
        segment_mib: roll to the next segment file (OUT.001.mcap, ...) once a file holds this
            many MiB; each segment is a whole MCAP file (0 = one file).
        precision_horizon: the scenario's float64 horizon K for the file's metadata, as the
            launcher computed it (agents/precision.py; default: none, as for a stable A). A
            relay role loads no SciPy: computing K here would slow every (re)start.
        processes: the agents of each agent process (process names, e.g. 0..3,4..6), for
            the file's metadata.
        realtime: a real-time run: its timing (mode, period, deadline, late rule, clock)
            goes into the metadata, and every agent's last AgentStep completes the record.
        speed: real time: the run's speed (period dt / speed).
    """
    groups = processes_flag(processes)
    if segment_mib < 0:
        raise UsageError(f"--segment-mib: must be 0 (off) or positive, got {segment_mib}")

    def body(session, sc, life):
        rec = Recorder(
            session,
            run_id,
            sc,
            out,
            segment_bytes=segment_mib << 20,
            precision_horizon=precision_horizon,
            processes=groups,
            speed=speed if realtime or sc.run.realtime else None,
        )
        n = record_until_stopped(rec, life)
        files = rec.log.paths
        where = str(out) if len(files) == 1 else f"{out} and {len(files) - 1} more segments"
        copies = f" ({rec.copies} messages put again were in it already: not written twice)"
        print(f"recorded {n} messages to {where}{copies if rec.copies else ''}", flush=True)
        return True

    return run_role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca,
                    realtime=realtime)  # fmt: skip
