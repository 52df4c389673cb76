"""The real-time figures: `testudo run --realtime` of formation-wedge at periods of 20, 10, 5
and 2 ms (docs/realtime.md), no attack, one process per agent.

Each period is one run of a few seconds (`--speed` = 100 ms / period, formation-wedge's dt
being 100 ms), its late rate and latencies read from the record (testudo.analysis.timing).
`realtime_min_period_ms` is the shortest of these periods with a late rate under 1 %, beside
the lockstep step time of formation-wedge measured in the same bench run (the lockstep
section's run): how close to lockstep's own pace real time keeps its deadlines. The figures
carry the machine's load: the 2 cores are shared.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from testudo.analysis.reader import read_run
from testudo.analysis.timing import timing_report
from testudo.frontend.bench import runs
from testudo.frontend.bench.figure import Context, Figure
from testudo.frontend.bench.runtime import _lockstep, workdir
from testudo.model.scenario import shipped_dir

PERIODS_MS = (20.0, 10.0, 5.0, 2.0)
LONGER_MS = (50.0, 100.0)  # realtime_min_period_ms looks here too when none of the above is
RUN_S = {False: 3.0, True: 1.0}  # seconds of steps per period (quick: 1 s)
ON_TIME = 0.01  # realtime_min_period_ms: a late rate under this


def _runs(ctx: Context) -> dict[float, dict[str, Any]]:
    if "realtime" not in ctx.cache:
        ctx.cache["realtime"] = {p: _measure(ctx, p) for p in PERIODS_MS}
    return ctx.cache["realtime"]


def _measure(ctx: Context, period: float) -> dict[str, Any]:
    """One run of formation-wedge (no attack) at `period` ms: its late rate and latencies."""
    dt_ms = 100.0  # formation-wedge's dt
    steps = round(RUN_S[ctx.quick] * 1e3 / period)
    out = workdir(ctx) / f"realtime-{period:g}ms"
    clean = _no_attack(shipped_dir() / "formation-wedge.toml", workdir(ctx))
    runs.timed_run(clean, out, steps=steps, per_proc=1, agents=7,
                   extra=("--realtime", "--speed", repr(dt_ms / period)))  # fmt: skip
    t = timing_report(read_run(out / "run.mcap"))
    p99 = [p["latency_ms_p99"] for p in t["per_link"] if p["latency_ms_p99"] is not None]
    return {"late_rate": t["late_rate"], "steps": steps,
            "latency_ms_p99": max(p99) if p99 else math.nan,
            "missed": sum(a["missed_steps"] for a in t["per_agent"])}  # fmt: skip


def _no_attack(wedge: Path, workdir: Path) -> Path:
    path = workdir / "formation-wedge-no-attack.toml"
    path.write_text(wedge.read_text().replace("probability = 0.3", "probability = 0.0"))
    return path


def _late(ctx: Context, period: float) -> Figure:
    r = _runs(ctx)[period]
    return Figure(
        value=r["late_rate"],
        unit="late share",
        note=f"formation-wedge, no attack, {r['steps']} steps at {period:g} ms; "
        f"{r['missed']} agent steps missed",
    )


def realtime_late_rate(ctx: Context) -> Figure | None:
    """The late share of the packets at a 20 ms period (50 Hz)."""
    return _late(ctx, 20.0)


def realtime_late_rate_10ms(ctx: Context) -> Figure | None:
    """The late share of the packets at a 10 ms period (100 Hz).

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    return _late(ctx, 10.0)


def realtime_late_rate_5ms(ctx: Context) -> Figure | None:
    """The late share of the packets at a 5 ms period (200 Hz).

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    return _late(ctx, 5.0)


def realtime_late_rate_2ms(ctx: Context) -> Figure | None:
    """The late share of the packets at a 2 ms period (500 Hz).

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    return _late(ctx, 2.0)


def realtime_latency_p99_ms(ctx: Context) -> Figure | None:
    """The worst link's p99 latency (sent -> received, one host's monotonic clock) at 20 ms."""
    r = _runs(ctx)
    at = {p: f"{v['latency_ms_p99']:.2f}" for p, v in r.items()}
    return Figure(
        value=r[20.0]["latency_ms_p99"],
        unit="ms",
        note="worst link at 20 ms, agent -> hub -> proxy -> hub -> agent; at "
        + ", ".join(f"{p:g} ms: {v}" for p, v in at.items()),
    )


def realtime_min_period_ms(ctx: Context) -> Figure | None:
    """The shortest measured period with a late rate under 1 % (20, 10, 5, 2 ms, and 50 and
    100 ms when none of those is), against the lockstep step time of formation-wedge in the
    same bench run."""
    r = dict(_runs(ctx))
    ok = [p for p in PERIODS_MS if r[p]["late_rate"] < ON_TIME]
    for p in LONGER_MS if not ok else ():
        r[p] = _measure(ctx, p)
        if r[p]["late_rate"] < ON_TIME:
            ok = [p]
            break
    step_ms = 1e3 / _lockstep(ctx)["cyclic"]["steps_per_s"]
    # none under 1 % even at 100 ms (formation-wedge's own dt): the least late, and says so
    value = min(ok) if ok else min(r, key=lambda p: (r[p]["late_rate"], p))
    return Figure(
        value=value,
        unit="ms",
        baseline=step_ms,
        baseline_name="lockstep step time of formation-wedge, same bench run",
        ratio=value / step_ms,
        note="late rates "
        + ", ".join(f"{p:g} ms: {v['late_rate']:.3f}" for p, v in r.items())
        + ("" if ok else f"; none under 1 %: the least late period, {value:g} ms"),
    )
