"""The exact noise floor against the Monte Carlo it replaces, on paper-example-1-robust.

`check` and the precision horizon measured the attacked floor by a short leader-frame Monte
Carlo (agents/precision.py, measured_floor: 16 runs x 300 steps, fast draws) before
agents/exact_floor.py gave it exactly. Both are timed here in the same bench run, each the
best of REPEATS after a warm-up call: the exact floor with its per-follower split, against the
Monte Carlo's one number (which carries its sampling error, a few %). The settle step (the
transient from x0 and P0, which the Monte Carlo does not give) is timed apart, in the note.
"""

from __future__ import annotations

import time
from typing import Any

from testudo.agents.exact_floor import exact_floor
from testudo.agents.precision import MEASURE_RUNS, MEASURE_STEPS, measured_floor
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import find_scenario, load_scenario

SCENARIO = "paper-example-1-robust"
REPEATS = 3


def _best(fn) -> tuple[float, Any]:
    fn()  # warm-up: imports, first calls
    best, out = float("inf"), None
    for _ in range(REPEATS):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def measure(ctx: Context) -> dict[str, Any]:
    """Both timings, once per bench run (cached in ctx)."""
    if "noise_floor" in ctx.cache:
        return ctx.cache["noise_floor"]
    sc = load_scenario(find_scenario(SCENARIO))
    exact_s, exact = _best(lambda: exact_floor(sc, settle=False))
    mc_s, mc = _best(lambda: measured_floor(sc))
    settle_s, _ = _best(lambda: exact_floor(sc))
    ctx.cache["noise_floor"] = out = {
        "exact_s": exact_s,
        "with_settle_s": settle_s,
        "mc_s": mc_s,
        "exact": exact.floor,
        "mc": mc,
        "modes": exact.modes,
        "states": exact.states,
    }
    return out


def floor_exact_s(ctx: Context) -> Figure:
    m = measure(ctx)
    return Figure(
        value=m["exact_s"],
        unit="s",
        baseline=m["mc_s"],
        baseline_name=f"Monte Carlo {MEASURE_RUNS} x {MEASURE_STEPS}",
        ratio=m["exact_s"] / m["mc_s"],
        note=f"{SCENARIO}: exact {m['exact']:.5g} ({m['modes']} modes, {m['states']} states; "
        f"{m['with_settle_s']:.3g} s with the settle step), Monte Carlo {m['mc']:.4g}; "
        "target ratio < 1",
    )


def floor_mc_s(ctx: Context) -> Figure:
    m = measure(ctx)
    return Figure(
        value=m["mc_s"],
        unit="s",
        note=f"{SCENARIO}: the leader-frame Monte Carlo the exact floor replaces",
    )
