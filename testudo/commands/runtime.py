"""The multi-process runtime's subcommands: `testudo run` and one subcommand per role.

Every role is a Zenoh client of the run's hub (`testudo router`), names its run with
`--run-id`, and takes the scenario from `--scenario FILE` or, when that is omitted, from the
run's scenario queryable: an agent started by hand on another host needs only `--connect`
and `--run-id`. Roles exit 0 after the last step, 1 when stopped early.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from testudo.errors import UserError

ScenarioPath = Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO")]
EndpointList = Annotated[tuple[str, ...], tyro.conf.UseAppendAction]


def _endpoints(connect: tuple[str, ...], listen: tuple[str, ...], mode: str = "client"):
    from network.session import Endpoints

    return Endpoints(connect=tuple(connect), listen=tuple(listen), mode=mode)


def _run_id(run_id: str) -> str:
    from network import names

    try:
        return names.check_run_id(run_id)
    except ValueError as exc:
        raise UserError(f"--run-id: {exc}") from None


def _role(connect, listen, run_id, scenario, steps, seed, body) -> int:
    """Open the client session, resolve the scenario, run `body(session, sc, life)`, close."""
    from network.role import Lifetime, open_client, resolve_scenario

    run_id = _run_id(run_id)
    life = Lifetime()
    session = open_client(_endpoints(connect, listen), life=life)
    try:
        sc = resolve_scenario(session, run_id, scenario, steps=steps, seed=seed, life=life)
        return 0 if body(session, sc, life) else 1
    finally:
        session.close()


def run(
    scenario: ScenarioPath,
    /,
    *,
    out: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    pace: float = 0.0,
    no_dashboard: bool = False,
    agents_per_process: int = 1,
    run_id: str | None = None,
    port: int | None = None,
    external: tuple[int, ...] = (),
    quiet: bool = False,
) -> int:
    """Run a scenario as separate processes over Zenoh and record DIR/run.mcap.

    Args:
        scenario: the scenario TOML file.
        out: the run's folder (default: a fresh runs/<timestamp>-<run_id>/).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        pace: cap the step rate at this many steps per second (0 = as fast as lockstep goes).
        no_dashboard: do not start the dashboard.
        agents_per_process: host this many agents in each agent process.
        run_id: the run id (default: a fresh one).
        port: the hub's loopback TCP port (default: a free one).
        external: agent ids NOT started here: they join with `testudo agent --connect`.
        quiet: no progress bar.
    """
    from testudo.launcher import Launch, launch

    _run_id(run_id or "x")
    return launch(
        Launch(
            scenario=scenario,
            out=out,
            steps=steps,
            seed=seed,
            pace=pace,
            dashboard=not no_dashboard,
            agents_per_process=agents_per_process,
            run_id=run_id,
            port=port,
            external=tuple(external),
            quiet=quiet,
        )
    )


def router(
    *,
    listen: EndpointList = (),
    connect: EndpointList = (),
    run_id: str | None = None,
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
) -> int:
    """The run's Zenoh hub (a router-mode session); with --run-id and --scenario it serves the
    scenario to processes that join without one.

    Args:
        listen: endpoints to listen on (repeatable; default tcp/127.0.0.1:7447).
        connect: other routers to connect to (repeatable).
        run_id: the run whose scenario to serve.
        scenario: the scenario TOML file to serve.
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
    """
    from network.role import Lifetime, declare_alive, serve_scenario
    from network.session import open_session
    from testudo.scenario import load_scenario

    if scenario is not None and run_id is None:
        raise UserError("--scenario: needs --run-id (the run it belongs to)")
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed) if scenario else None
    life = Lifetime()
    listen = listen or ("tcp/127.0.0.1:7447",)  # not the default: append would add to it
    session = open_session(_endpoints(connect, listen, mode="router"))
    try:
        held = []
        if run_id is not None:
            run_id = _run_id(run_id)
            if sc is not None:
                held.append(serve_scenario(session, run_id, sc))
            held.append(declare_alive(session, run_id, "router"))
        while not life.stop.wait(0.2):
            if life.done():
                break
        for h in held:
            h.undeclare()
        return 0
    finally:
        session.close()


def agent(
    *,
    connect: EndpointList,
    run_id: str,
    id: int | None = None,
    ids: str | None = None,
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
) -> int:
    """One agent process hosting agent --id I, or several (--ids 1,2,3).

    Args:
        connect: the hub's endpoint(s), e.g. tcp/127.0.0.1:7447 (repeatable).
        run_id: the run to join.
        id: the agent id (0 = leader).
        ids: several agent ids, comma-separated, in one process.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
    """
    from agents.process import AgentHost

    if (id is None) == (ids is None):
        raise UserError("agent: give exactly one of --id I or --ids I,J,...")
    try:
        hosted = (id,) if id is not None else tuple(int(s) for s in ids.split(","))
    except ValueError:
        raise UserError(f"--ids: {ids!r} is not a comma-separated list of integers") from None

    def body(session, sc, life):
        try:
            host = AgentHost(session, run_id, sc, hosted, life)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        try:
            return host.run()
        finally:
            host.close()

    return _role(connect, listen, run_id, scenario, steps, seed, body)


def proxy(
    *,
    connect: EndpointList,
    run_id: str,
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
) -> int:
    """The attack proxy: the only path between agents (Bernoulli DoS with bounded bursts).

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to serve.
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
    """
    from network.proxy import Proxy

    def body(session, sc, life):
        p = Proxy(session, run_id, sc, life)
        try:
            return p.run()
        finally:
            p.close()

    return _role(connect, listen, run_id, scenario, steps, seed, body)


def clock(
    *,
    connect: EndpointList,
    run_id: str,
    pace: float = 0.0,
    wait_for: tuple[str, ...] = (),
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
) -> int:
    """The step clock: allows step 0 once every role is alive, then caps the step rate.

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to drive.
        pace: steps per second (0 = unpaced lockstep).
        wait_for: roles to wait for besides the proxy and every agent (e.g. recorder).
        listen: endpoints to listen on (repeatable).
        scenario: the scenario file (default: fetched from the run).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
    """
    from network.clock import run_clock

    if pace < 0:
        raise UserError(f"--pace: {pace} is negative")

    def body(session, sc, life):
        expected = {"proxy", *(f"agent/{a.id}" for a in sc.agents), *wait_for}
        return run_clock(session, run_id, sc.run.steps, expected, life, hz=pace)

    return _role(connect, listen, run_id, scenario, steps, seed, body)


def record(
    *,
    connect: EndpointList,
    run_id: str,
    out: Path,
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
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
    """
    from network.recorder import Recorder, record_until_stopped

    def body(session, sc, life):
        rec = Recorder(session, run_id, sc, out)
        n = record_until_stopped(rec, life)
        print(f"recorded {n} messages to {out}", flush=True)
        return True

    return _role(connect, listen, run_id, scenario, steps, seed, body)


def attack(
    *,
    connect: EndpointList,
    run_id: str,
    force: int | None = None,
    release: int | None = None,
    exempt: int | None = None,
    probability: float | None = None,
    max_burst: int | None = None,
    stop_all: bool = False,
    enable: bool = False,
) -> int:
    """Send one live attack command to a run's proxy and exit.

    Args:
        connect: the hub's endpoint(s) (repeatable).
        run_id: the run to command.
        force: attack this receiver at every step.
        release: return this receiver to the scenario's attack (auto).
        exempt: never attack this receiver.
        probability: set alpha (with or without --max-burst).
        max_burst: set d, the longest attack burst.
        stop_all: switch every attack off.
        enable: switch attacks back on after --stop-all.
    """
    from network import codec, names
    from network.role import open_client
    from network.session import reliable_publisher

    cmds = []
    for agent_id, mode in ((force, "force"), (release, "auto"), (exempt, "off")):
        if agent_id is not None:
            cmds.append({"op": "agent", "agent": agent_id, "mode": mode})
    if probability is not None or max_burst is not None:
        cmd: dict = {"op": "set"}
        if probability is not None:
            cmd["probability"] = probability
        if max_burst is not None:
            cmd["max_burst"] = max_burst
        cmds.append(cmd)
    if stop_all:
        cmds.append({"op": "stop_all"})
    if enable:
        cmds.append({"op": "enable"})
    if len(cmds) != 1:
        raise UserError(
            "attack: give exactly one of --force, --release, --exempt, "
            "--probability/--max-burst, --stop-all, --enable"
        )
    run_id = _run_id(run_id)
    session = open_client(_endpoints(connect, ()), timeout=5.0)
    try:
        pub = reliable_publisher(session, names.attack_control(run_id))
        pub.put(codec.encode(cmds[0]))
        pub.undeclare()
    finally:
        session.close()
    print(codec.encode(cmds[0]).decode())
    return 0
