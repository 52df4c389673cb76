"""`testudo attack`: one live attack command to a running run (its proxy, or for a stall the
agent's process)."""

from __future__ import annotations

import threading

from testudo.frontend.commands.arg_types import EndpointList
from testudo.frontend.commands.flags import endpoints, run_id_flag
from testudo.frontend.errors import UsageError
from testudo.logformat import names
from testudo.model.attack_config import stall_problem
from testudo.model.errors import EndpointError
from testudo.model.hosts_config import FRAME_BYTES
from testudo.model.messages import (
    AttackCommand,
    Cut,
    Enable,
    LinkRate,
    SetAttack,
    SetMode,
    Stall,
    StopAll,
    SwitchModel,
    TuneModel,
    encode,
)
from testudo.network.role import AliveWatch, fetch_scenario, open_client
from testudo.network.session import reliable_publisher

TIMING_WAIT_S = 2.0  # a run of a lockstep file: how long to listen for real-time step timings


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
    model: str | None = None,
    on: bool = False,
    off: bool = False,
    target: int | None = None,
    set: EndpointList = (),
    stall: int | None = None,
    ms: float | None = None,
    partition: str | None = None,
    link: str | None = None,
    rate_mbit: float | None = None,
    queue_kb: float | None = None,
    wait: float = 10.0,
) -> int:
    """Send one live attack command to a run (its proxy; a stall to the agent's process), exit.

    The flags become one command (_commands), sent to the proxy (_send), or for --partition /
    --link to the host network (_host_command).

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
        model: a fault model of the scenario ([[attack.markov]], [[attack.budget]],
            [[attack.delay]]), a deception attack ([[attack.inject]], [[attack.replay]]) or
            in real time a latency model ([[attack.latency]]) by its name (its `name` key, or
            e.g. "markov[0]", "inject[0]", "latency[0]"): with --on or --off (for --target
            only, or all its receivers), or --set KEY=VALUE.
        on: switch --model on.
        off: switch --model off.
        target: the receiver --on / --off applies to.
        set: KEY=VALUE parameters of --model (repeatable), checked by the file's rules, e.g.
            --set p=0.2 --set r=0.5, for an injection --set value[0]=0.5 --set
            probability=0.3, for a latency --set ms=40 (or max_ms, mean_ms by its
            distribution).
        stall: real time: freeze this agent's process for --ms milliseconds, from now (as
            [[attack.stall]] does at a step); refused for a lockstep run.
        ms: how long --stall freezes the agent (or --partition cuts the host), in
            milliseconds (> 0).
        partition: `run --hosts`: cut this host's link for --ms milliseconds, from now.
        link: `run --hosts`: shape this host's link anew, at --rate-mbit (and --queue-kb).
        rate_mbit: the new rate of --link, in Mbit/s (> 0).
        queue_kb: the new tbf queue of --link, in KiB (default: as it is).
        wait: seconds to wait for the run's proxy (and for --stall the agent) to be up, and
            for --stall its scenario (a command sent to no proxy would be recorded but never
            applied).
    """
    cmds = _commands(force=force, release=release, exempt=exempt, probability=probability,
                     max_burst=max_burst, stop_all=stop_all, enable=enable, model=model, on=on,
                     off=off, target=target, set=set, stall=stall, ms=ms, partition=partition,
                     link=link)  # fmt: skip
    run_id = run_id_flag(run_id)
    if partition is not None or link is not None:
        if cmds or stall is not None:
            raise UsageError("attack: --partition / --link go alone")
        host_cmd = _host_cmd(partition, link, ms, rate_mbit, queue_kb)
        return _host_command(connect, run_id, host_cmd, wait)
    _send(connect, run_id, cmds[0], wait)
    print(encode(cmds[0]).decode())
    return 0


def _commands(
    *,
    force: int | None,
    release: int | None,
    exempt: int | None,
    probability: float | None,
    max_burst: int | None,
    stop_all: bool,
    enable: bool,
    model: str | None,
    on: bool,
    off: bool,
    target: int | None,
    set: EndpointList,
    stall: int | None,
    ms: float | None,
    partition: str | None,
    link: str | None,
) -> list[AttackCommand]:
    """attack's flags as proxy commands, checked (the flags as in `attack`): exactly one,
    or none with --partition / --link."""
    cmds: list[AttackCommand] = []
    for agent_id, mode in ((force, "force"), (release, "auto"), (exempt, "off")):
        if agent_id is not None:
            cmds.append(SetMode(agent_id, mode))
    if probability is not None or max_burst is not None:
        cmds.append(SetAttack(probability=probability, max_burst=max_burst))
    if stop_all:
        cmds.append(StopAll())
    if enable:
        cmds.append(Enable())
    if model is not None:
        cmds.append(_model_command(model, on, off, target, set))
    elif on or off or target is not None or set:
        raise UsageError("attack: --on, --off, --target and --set need --model NAME")
    if stall is not None and (partition is not None or link is not None):
        raise UsageError("attack: --stall goes alone")
    if stall is not None:
        if ms is None:
            raise UsageError("attack: --stall I needs --ms T, the milliseconds to freeze it")
        cmds.append(Stall(stall, ms))
    elif ms is not None and partition is None:
        raise UsageError("attack: --ms goes with --stall I or --partition HOST")
    if len(cmds) != 1 and partition is None and link is None:
        raise UsageError(
            "attack: give exactly one of --force, --release, --exempt, "
            "--probability/--max-burst, --stop-all, --enable, --model, --stall"
        )
    if stall is not None and ms is not None:
        if stall < 0:
            raise UsageError(f"attack: --stall: {stall} is not an agent id (they start at 0)")
        problem = stall_problem(stall + 1, stall, ms)  # here the ms; the id against the run's
        if problem is not None:
            raise UsageError(f"attack: --ms: {problem}")
    return cmds


def _send(connect: EndpointList, run_id: str, cmd: AttackCommand, wait: float) -> None:
    """Send `cmd` to the run's proxy once it is up (a stall checked against the run first)."""
    session = open_client(endpoints(connect, ()), timeout=5.0)  # TESTUDO_CREDENTIALS: cli
    try:
        watch = AliveWatch(session, run_id)
        missing = watch.wait({"proxy"}, timeout=wait)
        if missing:
            watch.undeclare()
            raise EndpointError(
                f"attack: no proxy of run {run_id} is up at {', '.join(connect)} after "
                f"{wait:g} s (is the run started, and are --run-id and --connect right?)"
            )
        if isinstance(cmd, Stall):
            _check_stall(session, watch, run_id, cmd, wait)
        watch.undeclare()
        pub = reliable_publisher(session, names.attack_control(run_id))
        pub.put(encode(cmd))
        pub.undeclare()
    finally:
        session.close()


def _host_cmd(partition: str | None, link: str | None, ms: float | None,
              rate_mbit: float | None, queue_kb: float | None) -> Cut | LinkRate:  # fmt: skip
    """The host command of --partition or --link, its numbers checked."""
    if partition is not None and link is not None:
        raise UsageError("attack: give one of --partition and --link")
    if partition is not None:
        if ms is None or not ms > 0:
            raise UsageError("attack: --partition HOST needs --ms T, a positive duration")
        return Cut(partition, ms)
    if rate_mbit is None or not rate_mbit > 0:
        raise UsageError("attack: --link HOST needs --rate-mbit R, a positive rate")
    if queue_kb is not None and queue_kb * 1024 < FRAME_BYTES:
        raise UsageError(f"attack: --queue-kb: {queue_kb:g} KiB is less than one packet "
                         f"({FRAME_BYTES} bytes)")  # fmt: skip
    return LinkRate(str(link), rate_mbit, queue_kb)


def _host_command(connect, run_id: str, cmd: Cut | LinkRate, wait: float) -> int:
    """Send a host command to the launcher of a `run --hosts`, its host checked first."""
    session = open_client(endpoints(connect, ()), timeout=5.0)
    try:
        sc = fetch_scenario(session, run_id, timeout=wait)
        hosts = [h.name for h in sc.hosts[1:]]
        if cmd.host not in hosts:
            known = ", ".join(hosts) or "it has no hosts"
            raise UsageError(f"attack: {cmd.host!r} is not a host of run {run_id} that can be "
                             f"cut off or shaped ({known})")  # fmt: skip
        watch = AliveWatch(session, run_id)
        missing = watch.wait({"launcher"}, timeout=wait)
        watch.undeclare()
        if missing:
            raise EndpointError(f"attack: the launcher of run {run_id} is not up")
        pub = reliable_publisher(session, names.hosts_control(run_id))
        pub.put(encode(cmd))
        pub.undeclare()
    finally:
        session.close()
    print(encode(cmd).decode())
    return 0


def _check_stall(session, watch: AliveWatch, run_id: str, cmd: Stall, wait: float) -> None:
    """A stall needs a real-time run, an agent of it, and that agent's process up."""
    sc = fetch_scenario(session, run_id, timeout=wait)
    problem = stall_problem(len(sc.agents), cmd.agent, cmd.ms)
    if problem is not None:
        raise UsageError(f"attack: --stall: {problem} in run {run_id}")
    if not sc.run.realtime:
        # `run --realtime` of a lockstep file serves the file's text: its agents' step
        # timings, one per step, say that it runs in real time all the same.
        listen = min(wait, max(TIMING_WAIT_S, 3 * sc.run.dt))
        came = threading.Event()
        sub = session.declare_subscriber(names.agent_step(run_id, "*"), lambda _s: came.set())
        try:
            realtime = came.wait(listen)
        finally:
            sub.undeclare()
        if not realtime:
            raise UsageError(
                f"attack: --stall: run {run_id} is a lockstep run ({sc.path}: run.mode = "
                f'"lockstep", and no agent step timing came in {listen:g} s); a stall needs a '
                "real-time run (testudo run --realtime)"
            )
    if watch.wait({f"agent/{cmd.agent}"}, timeout=wait):
        raise EndpointError(
            f"attack: --stall: agent {cmd.agent} of run {run_id} is not up after {wait:g} s"
        )


def _model_command(
    model: str, on: bool, off: bool, target: int | None, values: tuple[str, ...]
) -> AttackCommand:
    """SwitchModel or TuneModel from the --model flags."""
    if (on or off) == bool(values) or (on and off):
        raise UsageError("attack: --model takes one of --on, --off or --set KEY=VALUE")
    if on or off:
        return SwitchModel(model, on, target)
    if target is not None:
        raise UsageError("attack: --target goes with --on or --off, not --set")
    parsed: dict[str, float | str] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key or not raw:
            raise UsageError(f"attack: --set {item!r}: expected KEY=VALUE, e.g. p=0.2")
        try:
            parsed[key] = float(raw)
        except ValueError:
            parsed[key] = raw  # a word, e.g. strategy=greedy
    return TuneModel(model, parsed)
