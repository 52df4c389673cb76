"""`testudo proxy`: the attack proxy of a run."""

from __future__ import annotations

from pathlib import Path

from testudo.frontend.commands.flags import Repeatable, processes_flag, run_role
from testudo.frontend.errors import UsageError
from testudo.model.errors import ArgumentError
from testudo.network.proxy_factory import build_proxy


def proxy(
    *,
    connect: Repeatable,
    run_id: str,
    listen: Repeatable = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    step_timeout: float = 2.0,
    lost_after: int = 10,
    start_step: int = 0,
    tls_ca: Path | None = None,
    cfg: Repeatable = (),
    processes: str | None = None,
    realtime: bool = False,
    speed: float = 1.0,
) -> int:
    """The attack proxy, the only path between agents: every fault model and live command.

    It applies the scenario's Bernoulli DoS with bounded bursts, windows and periodic attacks,
    Gilbert-Elliott loss, budgeted jammers, delay and jitter, false-data injection and replay;
    checks every packet (malformed, late, foreign ones are refused and recorded); obeys live
    attack commands; and publishes each step's record of fates.

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to serve.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        step_timeout: seconds to wait for a silent agent's packet before stepping without it.
        lost_after: consecutive missing steps after which receivers leave a sender out of (9).
        start_step: the first step to process (a restarted proxy; the attack is fast-forwarded).
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
        processes: the agents of each agent process, as process names, e.g. 0..3,4..6
            (default: one process per agent).
        realtime: a real-time run: each packet forwarded as soon as its fate is decided,
            latency attacks held on the wall clock (docs/realtime.md).
        speed: real time: the run's speed (period dt / speed), as `testudo run --speed`.
    """
    groups = processes_flag(processes)
    if step_timeout <= 0 or lost_after < 0 or start_step < 0:
        raise UsageError("proxy: --step-timeout > 0, --lost-after >= 0, --start-step >= 0")

    if not speed > 0:
        raise UsageError(f"--speed: must be positive, got {speed:g}")

    def body(session, sc, life):
        try:
            p = build_proxy(
                session,
                run_id,
                sc,
                life,
                processes=groups,
                realtime=realtime,
                speed=speed,
                step_timeout=step_timeout,
                lost_after=lost_after,
                start_step=start_step,
            )
        except ArgumentError as exc:
            raise UsageError(f"--processes: {exc}") from None
        try:
            return p.run()
        finally:
            p.close()

    return run_role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca,
                    linger=True, realtime=realtime)  # fmt: skip
