"""The one factory of a run's attack proxy: lockstep (network/proxy.py) or real time
(network/proxy_realtime.py), for `testudo proxy` and the hub that hosts it (network/hub.py)."""

from __future__ import annotations

from collections.abc import Sequence

import zenoh

from testudo.agents.plugin_attack import restart_problem
from testudo.agents.timing import Timing
from testudo.model.errors import ScenarioError
from testudo.model.scenario import Scenario
from testudo.network.proxy import LOST_AFTER, STEP_TIMEOUT_S, Proxy
from testudo.network.proxy_realtime import RealtimeProxy
from testudo.network.role import Lifetime


def build_proxy(
    session: zenoh.Session,
    run_id: str,
    sc: Scenario,
    life: Lifetime,
    *,
    processes: Sequence[Sequence[int]] | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    step_timeout: float = STEP_TIMEOUT_S,
    lost_after: int = LOST_AFTER,
    start_step: int = 0,
) -> Proxy:
    """The run's proxy on an open session: real time when `realtime` or the scenario says so.

    Args:
        session: the proxy's Zenoh session.
        run_id: the run's id (names.name).
        sc: the run's scenario.
        life: the role's lifetime (stopped from outside).
        processes: the agents of each agent process (default: one process per agent).
        realtime: a real-time run (also when sc.run.realtime).
        speed: real time: the run's speed (period dt / speed).
        step_timeout: lockstep: seconds to wait for a silent agent's packet.
        lost_after: lockstep: consecutive missing steps before receivers drop a sender.
        start_step: the first step to process (a restarted proxy; lockstep: the attack
            fast-forwarded; a plug-in that saw cannot be restarted).

    Returns:
        The proxy; `run()` it, then `close()` it.

    Raises:
        ScenarioError: the scenario holds what the proxy cannot host
            (testudo.agents.plugin_attack.proxy_problem, restart_problem).
        ArgumentError: `processes` does not host every agent once.
    """
    why = restart_problem(sc, start_step)  # real time too: a plug-in that saw is lost
    if why is not None:
        raise ScenarioError(why)
    if realtime or sc.run.realtime:
        period = Timing.of(sc, speed=speed).period_ns
        return RealtimeProxy(session, run_id, sc, life, period_ns=period, processes=processes)
    return Proxy(
        session,
        run_id,
        sc,
        life,
        step_timeout=step_timeout,
        lost_after=lost_after,
        start_step=start_step,
        processes=processes,
    )
