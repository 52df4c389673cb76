"""`testudo sweep`: prints testudo.sweep (testudo/api/sweep.py): the noise floor over a grid."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from testudo.agents.batched import users_code
from testudo.api.simulate import controller_note
from testudo.api.sweep import sweep as sweep_grid
from testudo.api.tasks import open_executor
from testudo.frontend.commands.arg_types import ScenarioArg, as_flags
from testudo.frontend.errors import UsageError
from testudo.model.messages import json_text
from testudo.model.scenario import COMPENSATION_MODES, load_scenario


def parse_alpha(text: str, flag: str = "--alpha") -> list[float]:
    """ "a:b:n" (n evenly spaced values from a to b inclusive) or a comma list, all in [0, 1]."""
    try:
        if ":" in text:
            lo, hi, count = text.split(":")
            if int(count) < 1:
                raise ValueError
            values = [float(v) for v in np.linspace(float(lo), float(hi), int(count))]
        else:
            values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(
            f"{flag}: expected START:STOP:COUNT or a comma list, got {text!r}"
        ) from None
    if not all(0.0 <= v <= 1.0 for v in values):
        raise UsageError(f"{flag}: probabilities must lie in [0, 1], got {text!r}")
    return values


def parse_means(text: str) -> list[float]:
    """--mean-burst: a comma list of mean burst lengths, each >= 1."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"--mean-burst: expected a comma list of numbers, got {text!r}") from None
    if not all(v >= 1.0 for v in values):
        raise UsageError(f"--mean-burst: mean bursts must be >= 1, got {text!r}")
    return values


def parse_bursts(text: str) -> list[int]:
    """The burst bounds of --max-burst, a comma list of whole numbers >= 0.

    Args:
        text: the flag's value, e.g. "1,2,4".

    Raises:
        UsageError: anything else, in one line.
    """
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(
            f"--max-burst: expected a comma list of whole numbers, got {text!r}"
        ) from None
    if any(v < 0 for v in values):
        raise UsageError(f"--max-burst: must be >= 0, got {text!r}")
    return values


def sweep(
    scenario: ScenarioArg,
    /,
    *,
    alpha: str = "0:0.9:10",
    max_burst: str = "1,2,4,8",
    runs: int = 100,
    steps: int | None = None,
    seed: int | None = None,
    modes: str = ",".join(COMPENSATION_MODES),
    plots: Path | None = None,
    json: bool = False,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    mean_loss: str | None = None,
    mean_burst: str = "1,2,4,8",
    engine: Literal["batched", "exact"] = "batched",
    workers: int | None = None,
    dask: str | None = None,
) -> int:
    """The noise floor over a grid of attack settings, per compensation mode: where the
    formation breaks.

    Args:
        scenario: the scenario TOML file (its scope, targets and schedules are kept).
        alpha: attack probabilities, START:STOP:COUNT (inclusive) or a comma list.
        max_burst: the burst bounds d, a comma list.
        runs: Monte Carlo runs per cell (the same draws in every cell).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        modes: compensation modes to sweep, a comma list (default: all of them).
        plots: write one heat map per mode to this directory (sweep-MODE.png).
        json: print the grid as JSON (noise_floor[alpha][d], null where not finite;
            precision_lost_from[alpha][d]: the horizon K of an absolute-frame cell, or null).
        frame: "absolute", "leader" (relative to the leader's true state: exact, no float64
            horizon) or "auto" (leader when rho(A) > 1).
        mean_loss: sweep Gilbert-Elliott loss instead of Bernoulli: the stationary loss
            rates, START:STOP:COUNT or a comma list in [0, 1) (with --mean-burst; the
            scenario's first [[attack.markov]] keeps its reach, else every follower).
        mean_burst: the Gilbert-Elliott mean bursts 1/r for --mean-loss, a comma list (>= 1).
        engine: "batched" (a Monte Carlo per cell) or "exact" (each cell's stationary floor
            of the attacked loop, no runs; stationary Markov attacks only, see
            docs/robust-design.md).
        workers: run the cells on N local processes (0: every core); the numbers are
            the serial ones, bit for bit (docs/studies.md).
        dask: run the cells on the Dask scheduler at this address (tcp://HOST:PORT;
            needs `pip install testudo[dask]`).
    """
    markov = mean_loss is not None
    if markov:
        alphas, bursts = parse_alpha(mean_loss, "--mean-loss"), parse_means(mean_burst)
        if any(v >= 1.0 for v in alphas):
            raise UsageError(f"--mean-loss: rates must be below 1, got {mean_loss!r}")
    else:
        alphas, bursts = parse_alpha(alpha), parse_bursts(max_burst)
    with as_flags(), open_executor(workers, dask) as executor:
        sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed)
        if users_code(sc):
            print(controller_note(sc, "auto", frame), file=sys.stderr, flush=True)
        cells = len(alphas) * len(bursts) * len(modes.split(","))
        with Progress(transient=True, disable=json, console=Console(stderr=True)) as bar:
            task = bar.add_task("sweeping", total=cells)
            result = sweep_grid(
                sc,
                alpha=alphas,
                max_burst=bursts,
                runs=runs,
                modes=modes.split(","),
                frame=frame,
                mean_loss=alphas if markov else None,
                mean_burst=bursts,
                plots=plots,
                on_cell=lambda: bar.advance(task),
                engine=engine,
                executor=executor,
            )
    if json:
        print(json_text(result.to_dict()))
    else:
        _print_sweep(result.to_dict())
    return 0


def _print_sweep(res: dict) -> None:
    console = Console()
    for mode, grid in res["modes"].items():
        how = (
            "exact (stationary second moment)"
            if res.get("engine") == "exact"
            else f"{res['runs']} runs, {res['frame']} frame"
        )
        table = Table(title=f"{res['scenario']}: noise floor, compensation {mode!r}, {how}")
        row_key, col_key = res["rows"], res["cols"]
        table.add_column(f"{row_key} \\ {col_key}")
        for d in res[col_key]:
            table.add_column(f"{d:g}", justify="right")
        rows = zip(
            res[row_key], grid["noise_floor"], grid["diverged"], grid["precision_lost_from"],
            strict=True,
        )  # fmt: skip
        for a, row, div, lost in rows:
            cells = [
                "n/a"
                if v is None and not bad
                else "[red]diverges[/red]"
                if bad
                else f"{v:.3g}" + ("" if k is None else f" (<{k})")
                for v, bad, k in zip(row, div, lost, strict=True)
            ]
            table.add_row(f"{a:.2f}", *cells)
        console.print(table)
        if any(k is not None for row in grid["precision_lost_from"] for k in row):
            console.print(
                "(<K): absolute frame, precision lost from step K; floor and verdict from the "
                "steps before it (--frame leader has no such limit)"
            )
    if res.get("infeasible"):
        console.print("n/a: no Gilbert-Elliott chain has these means (p = mean_loss r / (1 - "
                      "mean_loss) would exceed 1)")  # fmt: skip
    for p in res.get("plots", []):
        console.print(f"wrote {p}")
