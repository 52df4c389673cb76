"""Studies on two local processes (testudo.api.tasks.LocalPool) against the same study serially.

Both sides run in the same bench run on the same scenario, alternated (serial, two workers,
serial, two workers, ...), and a figure is the median of the pairs' ratios: the machine's other
work then weighs on both sides alike. The parallel side's time includes starting its pool. The
numbers of both sides are the same, bit for bit; a figure says so in its note, or says where
they differ.

Wall time on a machine whose cores are busy with other work says little about the split, so
each note also gives the CPU seconds of both sides (the two workers summed, and the busier
one alone) and the load average: the CPU seconds hardly move with the load. The serial CPU
seconds over the busier worker's is the speedup a quiet machine would give, less the pool's
start and the parent's share.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import psutil

from testudo.api.simulate import simulate
from testudo.api.sweep import sweep
from testudo.api.tasks import LocalPool
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import load_scenario

WORKERS = 2
ALPHAS = tuple(float(a) for a in np.linspace(0.0, 0.9, 10))  # the 10 x 4 grid of the sweep
BURSTS = (1, 2, 4, 8)
REPEATS = (1, 3)  # alternated (serial, workers) pairs: quick, full


def _cpu(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def _serial(study: Callable[[Any], Any]) -> tuple[float, float, Any]:
    """(wall s, CPU s, result) of study(None) in this process."""
    me = psutil.Process()
    c0, t0 = _cpu(me), time.perf_counter()
    out = study(None)
    return time.perf_counter() - t0, _cpu(me) - c0, out


def _split(study: Callable[[Any], Any]) -> tuple[float, float, float, Any]:
    """(wall s, CPU s of this process and the workers, CPU s of the busier worker, result) of
    study(pool) on a pool of WORKERS processes started for it."""
    me = psutil.Process()
    c0, t0 = _cpu(me), time.perf_counter()
    with LocalPool(WORKERS) as pool:
        out = study(pool)
        workers = [_cpu(p) for p in me.children()]  # the pool's processes, before they exit
    wall = time.perf_counter() - t0
    return wall, _cpu(me) - c0 + sum(workers), max(workers, default=0.0), out


def _compare(ctx: Context, study: Callable[[Any], Any], same: Callable[[Any, Any], bool]) -> dict:
    """The alternated pairs of `study` serially and on the pool, and what they measured."""
    load0 = os.getloadavg()[0]
    pairs = []
    for _ in range(REPEATS[0] if ctx.quick else REPEATS[1]):
        s_wall, s_cpu, serial = _serial(study)
        p_wall, p_cpu, busiest, split = _split(study)
        pairs.append((s_wall, p_wall, s_cpu, p_cpu, busiest, same(serial, split)))
    s_wall, p_wall, s_cpu, p_cpu, busiest, equal = (list(col) for col in zip(*pairs, strict=True))
    return {
        "ratio": statistics.median(s / p for s, p in zip(s_wall, p_wall, strict=True)),
        "serial_s": statistics.median(s_wall),
        "split_s": statistics.median(p_wall),
        "note": (
            f"median of {len(pairs)} alternated pairs; CPU s serial "
            f"{statistics.median(s_cpu):.2f}, {WORKERS} workers {statistics.median(p_cpu):.2f} "
            f"(the busier {statistics.median(busiest):.2f}); load average {load0:.1f} -> "
            f"{os.getloadavg()[0]:.1f}; "
            + ("the serial numbers, bit for bit" if all(equal) else "NOT the serial numbers")
        ),
    }


def sweep_workers_speedup(ctx: Context) -> Figure:
    """A 10 x 4 sweep (one mode) with --workers 2 against the same sweep serially."""
    runs, steps = (10, 50) if ctx.quick else (100, 300)
    sc = load_scenario(ctx.scenario).with_overrides(steps=steps)
    kw = {"alpha": ALPHAS, "max_burst": BURSTS, "runs": runs, "modes": ("predict",)}
    got = _compare(ctx, lambda ex: sweep(sc, **kw, executor=ex),
                   lambda a, b: a.to_dict() == b.to_dict())  # fmt: skip
    return Figure(
        value=got["ratio"],
        unit="x",
        baseline=got["serial_s"],
        baseline_name="serial sweep, s",
        ratio=got["ratio"],
        note=f"10 x 4 cells x {runs} runs x {steps} steps of {sc.name}, {WORKERS} workers in "
        f"{got['split_s']:.2f} s (pool start included); {got['note']}",
    )


def mc_workers_speedup(ctx: Context) -> Figure:
    """simulate's Monte Carlo with --workers 2 against the same runs serially."""
    runs, steps = (200, 100) if ctx.quick else (2000, 1000)
    sc = load_scenario(ctx.scenario).with_overrides(steps=steps)
    got = _compare(ctx, lambda ex: simulate(sc, runs=runs, executor=ex),
                   lambda a, b: np.array_equal(a.ms, b.ms, equal_nan=True))  # fmt: skip
    return Figure(
        value=got["ratio"],
        unit="x",
        baseline=got["serial_s"],
        baseline_name="serial Monte Carlo, s",
        ratio=got["ratio"],
        note=f"{runs} runs x {len(sc.agents)} agents x {steps} steps of {sc.name}, {WORKERS} "
        f"workers in {got['split_s']:.2f} s (pool start included); {got['note']}",
    )
