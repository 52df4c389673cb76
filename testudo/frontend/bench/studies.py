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

Both sides run their BLAS on the threads a user's study gets (testudo.api.tasks.BLAS_THREADS:
one, in the serial study as in each worker), and each note says how many: the same count on
both sides, so the figure is the speedup a user gets from --workers, not from a serial side
slowed by BLAS threads that spin.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import psutil
from threadpoolctl import threadpool_info

from testudo.api.simulate import simulate
from testudo.api.sweep import sweep
from testudo.api.tasks import LocalPool, study_threads
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import load_scenario

WORKERS = 2
ALPHAS = tuple(float(a) for a in np.linspace(0.0, 0.9, 10))  # the 10 x 4 grid of the sweep
BURSTS = (1, 2, 4, 8)
REPEATS = (1, 3)  # alternated (serial, workers) pairs: quick, full


def _cpu(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def blas_threads() -> int:
    """The most threads any BLAS loaded in this process runs on."""
    return max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=1)


def _serial(study: Callable[[Any], Any]) -> tuple[float, float, Any]:
    """(wall s, CPU s, result) of study(None) in this process."""
    me = psutil.Process()
    c0, t0 = _cpu(me), time.perf_counter()
    out = study(None)
    return time.perf_counter() - t0, _cpu(me) - c0, out


def _split(study: Callable[[Any], Any]) -> tuple[float, float, float, Any, int]:
    """(wall s, CPU s of this process and the workers, CPU s of the busier worker, result,
    a worker's BLAS threads) of study(pool) on a pool of WORKERS processes started for it."""
    me = psutil.Process()
    c0, t0 = _cpu(me), time.perf_counter()
    with LocalPool(WORKERS) as pool:
        out = study(pool)
        workers = [_cpu(p) for p in me.children()]  # the pool's processes, before they exit
        q0 = time.perf_counter()
        threads = pool.submit(blas_threads).result()
        asked = time.perf_counter() - q0  # the question is not the study's time
    wall = time.perf_counter() - t0 - asked  # the pool's start and shutdown included
    return wall, _cpu(me) - c0 + sum(workers), max(workers, default=0.0), out, threads


def _compare(ctx: Context, study: Callable[[Any], Any], same: Callable[[Any, Any], bool]) -> dict:
    """The alternated pairs of `study` serially and on the pool, and what they measured."""
    load0 = os.getloadavg()[0]
    pairs = []
    for _ in range(REPEATS[0] if ctx.quick else REPEATS[1]):
        s_wall, s_cpu, serial = _serial(study)
        p_wall, p_cpu, busiest, split, threads = _split(study)
        pairs.append((s_wall, p_wall, s_cpu, p_cpu, busiest, same(serial, split)))
    s_wall, p_wall, s_cpu, p_cpu, busiest, equal = (list(col) for col in zip(*pairs, strict=True))
    with study_threads():  # as the serial study runs its BLAS
        serial_threads = blas_threads()
    bound = statistics.median(s_cpu) / max(statistics.median(busiest), 1e-9)  # CPU-based
    return {
        "ratio": statistics.median(s / p for s, p in zip(s_wall, p_wall, strict=True)),
        "serial_s": statistics.median(s_wall),
        "split_s": statistics.median(p_wall),
        "note": (
            f"median of {len(pairs)} alternated pairs; BLAS threads: {serial_threads} serial, "
            f"{threads} per worker; CPU s serial {statistics.median(s_cpu):.2f}, {WORKERS} "
            f"workers {statistics.median(p_cpu):.2f} (the busier {statistics.median(busiest):.2f}"
            f"; serial / busier {bound:.2f}); load average {load0:.1f} -> "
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
