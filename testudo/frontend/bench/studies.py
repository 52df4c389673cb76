"""Studies on two local processes (testudo.api.tasks.LocalPool) against the same study serially.

Both sides run in the same bench run on the same scenario, and the parallel side's time
includes starting its pool. The numbers of both sides are the same, bit for bit; a figure
says so in its note, or says where they differ. On a machine whose cores are busy with other
work the ratio falls towards 1: `machine.load_average_1min` says how busy it was.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from testudo.api.simulate import simulate
from testudo.api.sweep import sweep
from testudo.api.tasks import LocalPool
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import load_scenario

WORKERS = 2
ALPHAS = tuple(float(a) for a in np.linspace(0.0, 0.9, 10))  # the 10 x 4 grid of the sweep
BURSTS = (1, 2, 4, 8)


def _timed(fn) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _with_pool(fn) -> Any:
    with LocalPool(WORKERS) as pool:
        return fn(pool)


def sweep_workers_speedup(ctx: Context) -> Figure:
    """A 10 x 4 sweep (one mode) with --workers 2 against the same sweep serially."""
    runs, steps = (10, 50) if ctx.quick else (100, 300)
    sc = load_scenario(ctx.scenario).with_overrides(steps=steps)
    kw = {"alpha": ALPHAS, "max_burst": BURSTS, "runs": runs, "modes": ("predict",)}
    serial_s, serial = _timed(lambda: sweep(sc, **kw))
    split_s, split = _timed(lambda: _with_pool(lambda pool: sweep(sc, **kw, executor=pool)))
    same = serial.to_dict() == split.to_dict()
    return Figure(
        value=serial_s / split_s,
        unit="x",
        baseline=serial_s,
        baseline_name="serial sweep, s",
        ratio=serial_s / split_s,
        note=f"10 x 4 cells x {runs} runs x {steps} steps of {sc.name}, {WORKERS} workers in "
        f"{split_s:.2f} s (pool start included); "
        + ("the serial numbers, bit for bit" if same else "NOT the serial numbers"),
    )


def mc_workers_speedup(ctx: Context) -> Figure:
    """simulate's Monte Carlo with --workers 2 against the same runs serially."""
    runs, steps = (200, 100) if ctx.quick else (2000, 1000)
    sc = load_scenario(ctx.scenario).with_overrides(steps=steps)
    serial_s, serial = _timed(lambda: simulate(sc, runs=runs))
    split_s, split = _timed(lambda: _with_pool(lambda pool: simulate(sc, runs=runs,
                                                                     executor=pool)))  # fmt: skip
    same = np.array_equal(serial.ms, split.ms, equal_nan=True)
    return Figure(
        value=serial_s / split_s,
        unit="x",
        baseline=serial_s,
        baseline_name="serial Monte Carlo, s",
        ratio=serial_s / split_s,
        note=f"{runs} runs x {len(sc.agents)} agents x {steps} steps of {sc.name}, {WORKERS} "
        f"workers in {split_s:.2f} s (pool start included); "
        + ("the serial numbers, bit for bit" if same else "NOT the serial numbers"),
    )
