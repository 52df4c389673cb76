"""`testudo attack`: one live attack command to a running proxy."""

from __future__ import annotations

from testudo.commands.flags import EndpointList, endpoints, run_id_flag
from testudo.errors import EndpointError, UsageError
from testudo.messages import AttackCommand, Enable, SetAttack, SetMode, StopAll, encode
from testudo.network import names
from testudo.network.role import AliveWatch, open_client
from testudo.network.session import reliable_publisher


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
    if len(cmds) != 1:
        raise UsageError(
            "attack: give exactly one of --force, --release, --exempt, "
            "--probability/--max-burst, --stop-all, --enable"
        )
    run_id = run_id_flag(run_id)
    session = open_client(endpoints(connect, ()), timeout=5.0)  # TESTUDO_CREDENTIALS: cli
    try:
        watch = AliveWatch(session, run_id)
        missing = watch.wait({"proxy"}, timeout=wait)
        watch.undeclare()
        if missing:
            raise EndpointError(
                f"attack: no proxy of run {run_id} is up at {', '.join(connect)} after "
                f"{wait:g} s (is the run started, and are --run-id and --connect right?)"
            )
        pub = reliable_publisher(session, names.attack_control(run_id))
        pub.put(encode(cmds[0]))
        pub.undeclare()
    finally:
        session.close()
    print(encode(cmds[0]).decode())
    return 0
