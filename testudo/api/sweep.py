"""testudo.sweep: the noise floor over a grid of attack settings (testudo.agents.sweep).

Every cell runs on the same draws (common random numbers), so differences between cells come
from the attack settings, not from sampling noise. The floor is the mean of the last quarter
of the valid steps: a floor, not zero. With `executor=` each cell is a task (all its modes),
and the numbers are the serial ones, bit for bit (docs/studies.md).
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from testudo.agents.batched import batchable, users_code
from testudo.agents.sweep import sweep_grid, sweep_markov
from testudo.analysis.plots import figure_sweep
from testudo.api.results import Sweep
from testudo.api.simulate import as_scenario, resolve_frame
from testudo.api.tasks import check_executor, study_threads, task_mapper
from testudo.model.errors import ArgumentError, CoverageError
from testudo.model.scenario import COMPENSATION_MODES, Scenario


def sweep(
    scenario: Scenario | str | Path,
    *,
    alpha: Sequence[float] = tuple(np.linspace(0.0, 0.9, 10)),
    max_burst: Sequence[int] = (1, 2, 4, 8),
    runs: int = 100,
    steps: int | None = None,
    seed: int | None = None,
    modes: Sequence[str] = COMPENSATION_MODES,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    mean_loss: Sequence[float] | None = None,
    mean_burst: Sequence[float] = (1.0, 2.0, 4.0, 8.0),
    plots: Path | None = None,
    on_cell: Callable[[], None] | None = None,
    engine: Literal["batched", "exact"] = "batched",
    executor: cf.Executor | None = None,
) -> Sweep:
    """The noise floor over a grid of attack settings, per compensation mode.

    Args:
        scenario: a Scenario, a scenario file or a shipped scenario's name (its scope,
            targets and schedules are kept).
        alpha: the Bernoulli attack probabilities (rows), each in [0, 1].
        max_burst: the burst bounds d (columns), each >= 0.
        runs: Monte Carlo runs per cell (the same draws in every cell).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        modes: the compensation modes to sweep.
        frame: "absolute", "leader" (relative to the leader's true state: exact, no float64
            horizon) or "auto" (leader when rho(A) > 1).
        mean_loss: sweep Gilbert-Elliott loss instead of Bernoulli: the stationary loss rates
            (rows), each in [0, 1), with `mean_burst` (the mean bursts 1/r, columns, >= 1).
        mean_burst: see `mean_loss`.
        plots: write one heat map per mode to this directory (sweep-MODE.png).
        on_cell: called once per finished cell.
        engine: "batched" (a Monte Carlo per cell) or "exact" (each cell's stationary floor
            of the attacked loop, no runs; stationary Markov attacks only, see
            docs/robust-design.md).
        executor: run each cell (all its modes) as a task on this concurrent.futures.Executor
            (a ProcessPoolExecutor, a Dask client's get_executor(), an MPIPoolExecutor; None:
            serial); `on_cell` is then called once per mode as each cell's task finishes. The
            numbers are the serial ones, bit for bit.

    Returns:
        A Sweep: `noise_floor[mode]` (rows, cols) and the figures of `testudo sweep --json`
        (noise_floor[row][col], null where not finite; precision_lost_from[row][col]).
    """
    markov, rows, cols, mode_list = _axes(alpha, max_burst, mean_loss, mean_burst, modes, runs)
    check_executor(executor)
    sc = as_scenario(scenario).with_overrides(steps=steps, seed=seed)
    own = users_code(sc)  # its own controller or attacker: the per-agent loop, absolute
    grid = sweep_markov if markov else sweep_grid
    # auto: absolute where the per-agent loop runs (deception, detector), as `simulate`
    # resolves it
    used = resolve_frame(
        sc, "absolute" if own or sc.attack.plugin else frame, absolute=not batchable(sc)
    )
    mapper = None if executor is None else _mapper(executor, len(mode_list), on_cell)
    try:
        with study_threads():  # one BLAS thread, as on every worker (testudo.api.tasks)
            out = grid(sc, rows, cols, mode_list, runs, on_cell=on_cell, frame=used,
                       engine=engine, mapper=mapper)  # fmt: skip
    except CoverageError as exc:  # a cell the exact engine does not cover: name the argument
        raise ArgumentError(str(exc)) from None
    plot_paths = None if plots is None else tuple(figure_sweep(out, plots))
    return _result(sc, out, plot_paths)


def _result(sc: Scenario, out: dict, plots: tuple[Path, ...] | None) -> Sweep:
    """The Sweep of the grid's record `out` (agents/sweep.py): its floors as arrays."""
    rk, ck = out["rows"], out["cols"]
    with np.errstate(invalid="ignore"):
        floors = {
            m: np.array(g["noise_floor"], dtype=float)  # null (not finite) -> NaN
            for m, g in out["modes"].items()
        }
    return Sweep(
        scenario=sc,
        rows=(rk, np.array(out[rk])),
        cols=(ck, np.array(out[ck])),
        noise_floor=floors,
        diverged={m: np.array(g["diverged"], dtype=bool) for m, g in out["modes"].items()},
        grid=out,
        plots=plots,
    )


def _axes(
    alpha: Sequence[float],
    max_burst: Sequence[int],
    mean_loss: Sequence[float] | None,
    mean_burst: Sequence[float],
    modes: Sequence[str],
    runs: int,
) -> tuple[bool, list[float], list, list[str]]:
    """The grid checked (ArgumentError naming the argument): Gilbert-Elliott or not, the rows,
    the columns and the modes."""
    markov = mean_loss is not None
    rows = [float(v) for v in (mean_loss if markov else alpha)]
    if markov:
        cols: list = [float(v) for v in mean_burst]
        if not all(0.0 <= v < 1.0 for v in rows):
            raise ArgumentError(f"mean_loss: rates must lie in [0, 1), got {rows}")
        if not all(v >= 1.0 for v in cols):
            raise ArgumentError(f"mean_burst: mean bursts must be >= 1, got {cols}")
    else:
        cols = [int(v) for v in max_burst]
        if not all(0.0 <= v <= 1.0 for v in rows):
            raise ArgumentError(f"alpha: probabilities must lie in [0, 1], got {rows}")
        if any(v < 0 for v in cols):
            raise ArgumentError(f"max_burst: must be >= 0, got {cols}")
    mode_list = [m.strip() for m in modes]
    bad = [m for m in mode_list if m not in COMPENSATION_MODES]
    if bad:
        raise ArgumentError(f"modes: {bad[0]!r} is not one of {', '.join(COMPENSATION_MODES)}")
    if runs < 1:
        raise ArgumentError(f"runs: must be at least 1, got {runs}")
    return markov, rows, cols, mode_list


def _mapper(executor: cf.Executor, modes: int, on_cell: Callable[[], None] | None):
    """agents/sweep.py's mapper: the cells as tasks on `executor`, progress once per mode."""

    def done(_i: int) -> None:
        for _ in range(modes if on_cell is not None else 0):
            on_cell()

    return task_mapper(executor, "sweep", done)
