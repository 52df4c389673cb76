"""`testudo agent`: one process hosting one or more agents of a run."""

from __future__ import annotations

from pathlib import Path

from testudo.frontend.commands.flags import Repeatable, run_role
from testudo.frontend.errors import UsageError
from testudo.model.errors import MessageError
from testudo.model.messages import State, decode
from testudo.network.agent_host import AgentHost


def agent(
    *,
    connect: Repeatable,
    run_id: str,
    id: int | None = None,
    ids: str | None = None,
    listen: Repeatable = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    resume: Path | None = None,
    tls_ca: Path | None = None,
    cfg: Repeatable = (),
    realtime: bool = False,
) -> int:
    """One agent process hosting agent --id I, or several (--ids 1,2,3): the agent core over
    Zenoh (filter (6), predictor (7), protocol (9) or the scenario's own controller).

    Args:
        connect: the hub's endpoint(s), e.g. tcp/127.0.0.1:7447 (repeatable).
        run_id: the run to join.
        id: the agent id (0 = leader).
        ids: several agent ids, comma-separated, in one process.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        resume: a JSON file {agent id: its last state record (testudo.model.messages.State)}: rejoin
            a running run from it.
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
        realtime: read --scenario FILE in real-time mode, as `testudo run FILE --realtime`
            gives it (the agents learn the run's timing from the clock's tick).
    """
    if (id is None) == (ids is None):
        raise UsageError("agent: give exactly one of --id I or --ids I,J,...")
    try:
        hosted = (id,) if id is not None else tuple(int(s) for s in ids.split(","))
    except ValueError:
        raise UsageError(f"--ids: {ids!r} is not a comma-separated list of integers") from None
    states = None
    if resume is not None:
        try:
            states = decode(resume.read_bytes(), dict[int, State])
        except OSError as exc:
            raise UsageError(f"--resume {resume}: cannot read: {exc.strerror}") from None
        except MessageError as exc:
            raise UsageError(f"--resume {resume}: {exc}") from None
        if set(states) != set(hosted):
            raise UsageError(f"--resume {resume}: needs the states of agents {list(hosted)}")

    def body(session, sc, life):
        try:
            host = AgentHost(session, run_id, sc, hosted, life, resume=states)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        try:
            return host.run()
        finally:
            host.close()

    return run_role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca,
                    linger=True, realtime=realtime)  # fmt: skip
