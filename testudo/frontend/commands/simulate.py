"""`testudo simulate`: prints testudo.simulate (testudo/api/simulate.py), which does the work."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from testudo.agents.batched import users_code
from testudo.agents.measures import windows
from testudo.api.simulate import controller_note, resolve_frame
from testudo.api.simulate import simulate as simulate_scenario
from testudo.api.tasks import open_executor
from testudo.frontend.commands.arg_types import ScenarioArg, as_flags
from testudo.model.messages import json_text
from testudo.model.scenario import Scenario, load_scenario

__all__ = ["resolve_frame", "simulate"]


def simulate(
    scenario: ScenarioArg,
    /,
    *,
    runs: int = 1,
    steps: int | None = None,
    seed: int | None = None,
    json: bool = False,
    record: Path | None = None,
    engine: Literal["auto", "batched", "reference"] = "auto",
    fast_draws: bool = False,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    realtime: bool = False,
    fates: Path | None = None,
    workers: int | None = None,
    dask: str | None = None,
) -> int:
    """In-process Monte Carlo of the whole closed loop with attacks.

    Args:
        scenario: the scenario TOML file.
        runs: Monte Carlo runs (independent noise and attack draws, one seed).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        json: print the results as JSON (key ms_consensus_error: one number per step).
        record: with --runs 1, write the runtime's MCAP channels to this file.
        engine: "batched" (vectorised over runs), "reference" (the per-agent cores, filterpy)
            or "auto" (batched unless --record). Both give the same numbers.
        fast_draws: batched engine only: draw all noise from one generator (faster; not the
            agents' own streams, so not comparable run by run with `testudo run`).
        frame: "absolute" (the agents' own coordinates, as `testudo run`), "leader" (relative
            to the leader's true state: exact, no float64 horizon) or "auto" (leader when
            rho(A) > 1, absolute otherwise; absolute with --record).
        realtime: real-time mode in virtual time (also when the file says run.mode =
            "realtime"): the latency and stall attacks drawn with the seed, deadlines and the
            late rule applied; --record writes the fates too (docs/realtime.md).
        fates: replay the fates of this real-time record (RUN.mcap): what each follower had
            at its deadline and the steps each agent missed; gives that run's states bit for
            bit.
        workers: run the study's tasks on N local processes (0: every core); the numbers are
            the serial ones, bit for bit (docs/studies.md).
        dask: run the study's tasks on the Dask scheduler at this address (tcp://HOST:PORT;
            needs `pip install testudo[dask]`).
    """
    with as_flags(), open_executor(workers, dask) as executor:
        sc = (load_scenario(scenario, realtime=realtime or fates is not None)
              if runs >= 1 else None)  # fmt: skip
        if sc is not None and users_code(sc):
            print(controller_note(sc, engine, frame), file=sys.stderr, flush=True)
        big = sc is not None and runs * (steps or sc.run.steps) * len(sc.agents) > 200_000
        with Progress(transient=True, disable=not big or json, console=Console(stderr=True)) as bar:
            task = bar.add_task("simulating", total=None)
            result = simulate_scenario(
                scenario if sc is None else sc,
                runs=runs,
                steps=steps,
                seed=seed,
                engine=engine,
                frame=frame,
                fast_draws=fast_draws,
                record=record,
                on_progress=lambda done, total: bar.update(task, completed=done, total=total),
                realtime=realtime,
                fates=fates,
                executor=executor,
            )
    if json:
        print(json_text(result.to_dict()))
    else:
        _print_table(result.scenario, result.to_dict())
        if fates is not None:
            print(f"replay of {fates}: {result.figures['fates_replay']}")
    return 0


def _print_table(sc: Scenario, res: dict) -> None:
    ms = res["ms_consensus_error"]
    se = res["ms_std_error"]
    T = len(ms)
    table = Table(title=f"{sc.name}: mean-square consensus error over {res['runs']} run(s)")
    table.add_column("steps")
    table.add_column("E||z_i - z_0 - f_i||^2", justify="right")
    if se is not None:
        table.add_column("± std error", justify="right")
    lost = res["precision_lost_from"]
    for lo, hi in windows(T):
        mark = " (precision lost)" if lost is not None and hi > lost else ""
        row = [f"{lo}..{hi - 1}", f"{np.mean(ms[lo:hi]):.4g}{mark}"]
        if se is not None:
            row.append(f"{np.sqrt(np.mean(np.square(se[lo:hi]))):.2g}")
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(
        f"attack rate: nominal {res['attack_rate_nominal']:.3f}, effective "
        f"{res['attack_rate_effective']:.3f}, measured {res['attack_rate_measured']:.3f}"
    )
    console.print(
        f"{res['engine']} engine, {res['frame']} frame: {res['elapsed_s']:.2f} s, "
        f"{res['agent_steps_per_s']:.3g} agent-steps/s"
    )
    K = res["precision_horizon"]
    if K is not None:
        console.print(
            f"float64 precision horizon of absolute coordinates: step {K}"
            + (" (the leader frame has none)" if res["frame"] == "leader" else "")
        )
    g = res["growth_per_step"]
    rate = "" if g is None else f", x{g:.4g} per step"
    if res["diverged"]:
        console.print(f"verdict: DIVERGES (the error grows{rate}; final error {res['final']:.3g})")
    else:
        pm = (
            "" if res["noise_floor_std_error"] is None else f" ± {res['noise_floor_std_error']:.2g}"
        )
        where = "the last quarter" if lost is None else f"the last quarter of steps 0..{lost - 1}"
        console.print(
            f"verdict: settles at a noise floor of {res['noise_floor']:.4g}{pm} "
            f"(mean of {where}; a floor, not zero)"
        )
    if lost is not None:
        console.print(
            f"precision lost from step {lost}: absolute coordinates grow as rho(A)^k and the "
            "error past it is rounding, not the loop (--frame leader has no such limit)"
        )
