"""`testudo dashboard`: the live viser dashboard of a run, as its own process."""

from __future__ import annotations

from pathlib import Path

from testudo.dashboard.app import DashboardApp
from testudo.frontend.commands.flags import run_id_flag
from testudo.frontend.errors import UsageError
from testudo.model.scenario import load_scenario
from testudo.network import security
from testudo.network.role import Lifetime, fetch_scenario
from testudo.network.session import Endpoints, open_session


def dashboard(
    *,
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",),
    run_id: str,
    scenario: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    port: int = 8080,
    host: str = "127.0.0.1",
    fps: float = 20.0,
    scenario_timeout: float = 20.0,
    realtime: bool = False,
) -> int:
    """The live viser dashboard of a run: formation, plots, status, attack and clock controls.

    Prints one line "dashboard: http://127.0.0.1:PORT" once it serves, then runs until
    interrupted (Ctrl-C or SIGTERM).

    Args:
        connect: Zenoh endpoints of the run's router.
        run_id: The run to watch and drive.
        scenario: The run's scenario file; without it the dashboard asks the run for it.
        steps: The run's override of the scenario's run.steps (as `testudo run --steps`).
        seed: The run's override of the scenario's run.seed (shown, not used).
        port: Web port (0 = a free port; a taken port moves to the next free one).
        host: Address to serve on (loopback by default).
        fps: Frames drawn per second at most; intermediate states are skipped, never lost.
        scenario_timeout: Seconds to wait for the run's scenario when no file is given.
        realtime: Read the scenario file in real-time mode, as `testudo run --realtime` gives it.
    """
    run_id_flag(run_id)
    if not 0 <= port <= 65535:
        raise UsageError(f"--port: {port} is not a TCP port (0-65535)")
    if fps <= 0:
        raise UsageError(f"--fps: must be positive, got {fps:g}")
    spec = load_scenario(scenario, realtime=realtime) if scenario is not None else None
    life = Lifetime()  # SIGINT / SIGTERM, and the launcher's death (the parent watch)
    session = open_session(Endpoints(connect=connect, config=security.client_config_from_env()))
    try:
        if spec is None:
            spec = fetch_scenario(session, run_id, timeout=scenario_timeout)
        spec = spec.with_overrides(steps=steps, seed=seed)
        app = DashboardApp(spec, run_id, session, host=host, port=port, fps=fps)
        try:
            print(f"dashboard: http://{host}:{app.port}", flush=True)
            while not life.stop.wait(0.5):
                if life.done():
                    break
        finally:
            app.close()
    finally:
        session.close()
    return 0
