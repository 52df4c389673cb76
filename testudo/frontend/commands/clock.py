"""`testudo clock`: the step clock of a run."""

from __future__ import annotations

from pathlib import Path

from testudo.agents.timing import Timing
from testudo.frontend.commands.flags import Repeatable, run_role
from testudo.frontend.errors import UsageError
from testudo.network.clock import run_clock, run_realtime_clock


def clock(
    *,
    connect: Repeatable,
    run_id: str,
    pace: float = 0.0,
    wait_for: Repeatable = (),
    listen: Repeatable = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    done: int = -1,
    tls_ca: Path | None = None,
    cfg: Repeatable = (),
    realtime: bool = False,
    speed: float = 1.0,
) -> int:
    """The step clock: allows step 0 once every role is alive, then paces the steps; pause,
    resume and single steps live.

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to drive.
        pace: steps per second (0 = unpaced lockstep).
        wait_for: a role to wait for besides the proxy and every agent, e.g. recorder.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        done: the last step the proxy finished (a restarted clock continues from it).
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
        realtime: a real-time run: tick 0 fixed once every role is alive, then one tick per
            period on each process's own clock (docs/realtime.md).
        speed: real time: the run's speed (period dt / speed).
    """
    if pace < 0:
        raise UsageError(f"--pace: {pace} is negative")
    if not speed > 0:
        raise UsageError(f"--speed: must be positive, got {speed:g}")

    def body(session, sc, life):
        expected = {"proxy", *(f"agent/{a.id}" for a in sc.agents), *wait_for}
        if done >= 0:
            expected = {"proxy"}  # a restart: agents may be down, the run goes on anyway
        if realtime or sc.run.realtime:
            period = Timing.of(sc, speed=speed).period_ns
            return run_realtime_clock(session, run_id, sc.run.steps, period, expected, life)
        return run_clock(session, run_id, sc.run.steps, expected, life, hz=pace, done=done)

    return run_role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca,
                    realtime=realtime)  # fmt: skip
