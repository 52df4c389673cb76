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


def _cfg_pairs(cfg: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """--cfg KEY:VALUE (zenoh-python style: VALUE is JSON5) into (key, value) pairs."""
    out = []
    for item in cfg:
        key, sep, value = item.partition(":")
        if not sep or not key or not value:
            raise UserError(
                f"--cfg {item!r}: expected KEY:VALUE, e.g. transport/link/tx/lease:2000"
            )
        out.append((key, value))
    return tuple(out)


def _endpoints(
    connect: tuple[str, ...],
    listen: tuple[str, ...],
    mode: str = "client",
    *,
    cfg: tuple[str, ...] = (),
    tls_ca: Path | None = None,
):
    """Endpoints plus this process's credentials (TESTUDO_CREDENTIALS), --tls-ca and --cfg."""
    from network import security
    from network.session import Endpoints

    config = security.client_config_from_env() if mode == "client" else ()
    if tls_ca is not None:
        config += security.tls_connect_config(tls_ca)
    config += _cfg_pairs(cfg)
    return Endpoints(connect=tuple(connect), listen=tuple(listen), mode=mode, config=config)


def _run_id(run_id: str) -> str:
    from network import names

    try:
        return names.check_run_id(run_id)
    except ValueError as exc:
        raise UserError(f"--run-id: {exc}") from None


def _role(connect, listen, run_id, scenario, steps, seed, body, *, cfg=(), tls_ca=None) -> int:
    """Open the client session, resolve the scenario, run `body(session, sc, life)`, close."""
    from network.role import Lifetime, open_client, resolve_scenario

    run_id = _run_id(run_id)
    life = Lifetime()
    ep = _endpoints(connect, listen, cfg=cfg, tls_ca=tls_ca)
    session = open_client(ep, life=life)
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
    restart: bool = False,
    step_timeout: float = 2.0,
    no_auth: bool = False,
    acl_log: bool = False,
    listen: EndpointList = (),
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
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
        restart: start a dead agent process again; it rejoins from its last state.
        step_timeout: seconds the proxy waits for a silent agent before stepping without it.
        no_auth: an open router (no per-run credentials, no access control): debugging only.
        acl_log: the router logs every access decision to DIR/logs/router.log (large).
        listen: extra endpoints the hub listens on, for agents on other hosts, e.g.
            tls/0.0.0.0:7448 (repeatable; the run's own processes stay on loopback).
        tls_cert: the hub's certificate for tls/ endpoints (with --tls-key).
        tls_key: the certificate's private key.
    """
    from testudo.launcher import Launch, launch

    if (tls_cert is None) != (tls_key is None):
        raise UserError("--tls-cert and --tls-key go together")

    _run_id(run_id or "x")
    if step_timeout <= 0:
        raise UserError(f"--step-timeout: must be positive, got {step_timeout:g}")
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
            restart=restart,
            step_timeout=step_timeout,
            auth=not no_auth,
            acl_log=acl_log,
            listen=tuple(listen),
            tls_cert=tls_cert,
            tls_key=tls_key,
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
    auth: Path | None = None,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    cfg: EndpointList = (),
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
        auth: the run's user:password dictionary: admit only those users, each on its own keys
            (network/security access control; needs --run-id).
        tls_cert: server certificate for tls/HOST:PORT endpoints (with --tls-key).
        tls_key: the certificate's private key.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
    """
    import zenoh

    from network import security
    from network.role import Lifetime, declare_alive, serve_scenario
    from network.session import open_session
    from testudo.scenario import load_scenario

    if scenario is not None and run_id is None:
        raise UserError("--scenario: needs --run-id (the run it belongs to)")
    if auth is not None and run_id is None:
        raise UserError("--auth: needs --run-id (the run whose keys it guards)")
    if (tls_cert is None) != (tls_key is None):
        raise UserError("--tls-cert and --tls-key: give both or neither")
    zenoh.init_log_from_env_or("error")  # RUST_LOG=security.ACL_LOG shows every denial
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed) if scenario else None
    life = Lifetime()
    listen = listen or ("tcp/127.0.0.1:7447",)  # not the default: append would add to it
    ep = _endpoints(connect, listen, mode="router", cfg=cfg)
    extra: tuple[tuple[str, str], ...] = ()
    if auth is not None:
        extra += security.router_config(security.load_dictionary(auth), _run_id(run_id))
    if tls_cert is not None and tls_key is not None:
        extra += security.tls_listen_config(security.TestCA(Path(), tls_key, tls_cert))
    import dataclasses

    session = open_session(dataclasses.replace(ep, config=extra + ep.config))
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
    resume: Path | None = None,
    tls_ca: Path | None = None,
    cfg: EndpointList = (),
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
        resume: a JSON file {agent id: its last state record}: rejoin a running run from it.
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
    """
    import json

    from agents.process import AgentHost

    if (id is None) == (ids is None):
        raise UserError("agent: give exactly one of --id I or --ids I,J,...")
    try:
        hosted = (id,) if id is not None else tuple(int(s) for s in ids.split(","))
    except ValueError:
        raise UserError(f"--ids: {ids!r} is not a comma-separated list of integers") from None
    states = None
    if resume is not None:
        try:
            states = {int(k): v for k, v in json.loads(resume.read_text()).items()}
        except (OSError, ValueError, AttributeError) as exc:
            raise UserError(f"--resume {resume}: {exc}") from None
        if set(states) != set(hosted):
            raise UserError(f"--resume {resume}: needs the states of agents {list(hosted)}")

    def body(session, sc, life):
        try:
            host = AgentHost(session, run_id, sc, hosted, life, resume=states)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        try:
            return host.run()
        finally:
            host.close()

    return _role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca)


def proxy(
    *,
    connect: EndpointList,
    run_id: str,
    listen: EndpointList = (),
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    step_timeout: float = 2.0,
    lost_after: int = 10,
    start_step: int = 0,
    tls_ca: Path | None = None,
    cfg: EndpointList = (),
) -> int:
    """The attack proxy: the only path between agents (Bernoulli DoS with bounded bursts).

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
    """
    from network.proxy import Proxy

    if step_timeout <= 0 or lost_after < 0 or start_step < 0:
        raise UserError("proxy: --step-timeout > 0, --lost-after >= 0, --start-step >= 0")

    def body(session, sc, life):
        p = Proxy(session, run_id, sc, life, step_timeout=step_timeout, lost_after=lost_after,
                  start_step=start_step)  # fmt: skip
        try:
            return p.run()
        finally:
            p.close()

    return _role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca)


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
    done: int = -1,
    tls_ca: Path | None = None,
    cfg: EndpointList = (),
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
        done: the last step the proxy finished (a restarted clock continues from it).
        tls_ca: trust only this CA certificate on tls/ endpoints.
        cfg: extra Zenoh config KEY:VALUE (JSON5 value; repeatable).
    """
    from network.clock import run_clock

    if pace < 0:
        raise UserError(f"--pace: {pace} is negative")

    def body(session, sc, life):
        expected = {"proxy", *(f"agent/{a.id}" for a in sc.agents), *wait_for}
        if done >= 0:
            expected = {"proxy"}  # a restart: agents may be down, the run goes on anyway
        return run_clock(session, run_id, sc.run.steps, expected, life, hz=pace, done=done)

    return _role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca)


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
    from network.recorder import Recorder, record_until_stopped

    def body(session, sc, life):
        rec = Recorder(session, run_id, sc, out)
        n = record_until_stopped(rec, life)
        print(f"recorded {n} messages to {out}", flush=True)
        return True

    return _role(connect, listen, run_id, scenario, steps, seed, body, cfg=cfg, tls_ca=tls_ca)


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
    wait: float = 10.0,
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
        wait: seconds to wait for the run's proxy to be up (a command sent to no proxy
            would be recorded but never applied).
    """
    from network import codec, names
    from network.role import AliveWatch, open_client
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
    session = open_client(_endpoints(connect, ()), timeout=5.0)  # TESTUDO_CREDENTIALS: cli
    try:
        watch = AliveWatch(session, run_id)
        missing = watch.wait({"proxy"}, timeout=wait)
        watch.undeclare()
        if missing:
            raise UserError(
                f"attack: no proxy of run {run_id} is up at {', '.join(connect)} after "
                f"{wait:g} s (is the run started, and are --run-id and --connect right?)"
            )
        pub = reliable_publisher(session, names.attack_control(run_id))
        pub.put(codec.encode(cmds[0]))
        pub.undeclare()
    finally:
        session.close()
    print(codec.encode(cmds[0]).decode())
    return 0
