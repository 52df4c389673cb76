"""Monte Carlo figures: the batched engine (testudo.agents.batched) against the per-agent loop.

The baseline is the reference path itself: :func:`testudo.agents.simulate.run_once` (one AgentCore
per agent, filterpy's KalmanFilter, the AttackModel), run after run, on the same scenario
and in the same bench run. Rates are agent-steps per second of wall-clock time; the CPU
seconds are kept too, because the machine's cores are shared.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from testudo.agents.batched import simulate_batch
from testudo.agents.simulate import run_once
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import load_scenario

TARGET_SECONDS = 10.0  # 1000 runs x 7 agents x 1000 steps in under 10 s


def _timed(fn) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def measure(ctx: Context) -> dict[str, Any]:
    """Both rates, measured once per bench run (cached in ctx)."""
    if "mc" in ctx.cache:
        return ctx.cache["mc"]

    sc = load_scenario(ctx.scenario)
    agents = len(sc.agents)
    loop_runs, loop_steps = (2, 150) if ctx.quick else (3, 300)
    batch_runs, batch_steps = (500, 200) if ctx.quick else (1000, 1000)
    loop_sc = sc.with_overrides(steps=loop_steps)
    batch_sc = sc.with_overrides(steps=batch_steps)
    with np.errstate(over="ignore", invalid="ignore"):
        run_once(sc.with_overrides(steps=5))  # warm-up: imports, first calls
        simulate_batch(sc.with_overrides(steps=5), 2)
        loop_wall, loop_cpu = _timed(lambda: [run_once(loop_sc, run=r) for r in range(loop_runs)])
        batch_wall, batch_cpu = _timed(lambda: simulate_batch(batch_sc, batch_runs))
    loop_work, batch_work = loop_runs * loop_steps * agents, batch_runs * batch_steps * agents
    ctx.cache["mc"] = out = {
        "scenario": sc.name,
        "agents": agents,
        "loop": {"runs": loop_runs, "steps": loop_steps, "wall_s": loop_wall, "cpu_s": loop_cpu},
        "batched": {
            "runs": batch_runs,
            "steps": batch_steps,
            "wall_s": batch_wall,
            "cpu_s": batch_cpu,
        },
        "loop_rate": loop_work / loop_wall,
        "batched_rate": batch_work / batch_wall,
        "loop_rate_cpu": loop_work / max(loop_cpu, 1e-9),
        "batched_rate_cpu": batch_work / max(batch_cpu, 1e-9),
    }
    return out


def agent_steps_per_s(ctx: Context) -> Figure:
    """The batched engine's agent-steps a second, against the per-agent loop's.

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    m = measure(ctx)
    b = m["batched"]
    return Figure(
        value=m["batched_rate"],
        unit="agent-steps/s",
        baseline=m["loop_rate"],
        baseline_name="per-agent loop (filterpy)",
        ratio=m["batched_rate"] / m["loop_rate"],
        note=f"{b['runs']} runs x {m['agents']} agents x {b['steps']} steps of {m['scenario']}",
    )


def speedup_vs_loop(ctx: Context) -> Figure:
    """How many times faster the batched engine is than the per-agent loop.

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    m = measure(ctx)
    speedup = m["batched_rate"] / m["loop_rate"]
    cpu_speedup = m["batched_rate_cpu"] / m["loop_rate_cpu"]
    return Figure(
        value=speedup,
        unit="x",
        baseline=1.0,
        baseline_name="per-agent loop = 1",
        ratio=speedup,
        note=f"by CPU time {cpu_speedup:.0f}x; target >= 100x",
    )


def target_case_seconds(ctx: Context) -> Figure:
    """Seconds for 1000 runs x N agents x 1000 steps: measured (full) or projected (quick)."""
    m = measure(ctx)
    work = 1000 * m["agents"] * 1000
    b = m["batched"]
    measured = b["runs"] == 1000 and b["steps"] == 1000
    value = b["wall_s"] if measured else work / m["batched_rate"]
    loop_s = work / m["loop_rate"]
    how = "measured" if measured else "projected from the quick run"
    return Figure(
        value=value,
        unit="s",
        baseline=loop_s,
        baseline_name="per-agent loop, projected",
        ratio=value / loop_s,
        note=f"{how}, {m['agents']} agents; CPU {work / m['batched_rate_cpu']:.2f} s; "
        f"target < {TARGET_SECONDS:g} s",
    )
