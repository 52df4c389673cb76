"""The exact noise floor against the Monte Carlo it replaces, on paper-example-1-robust.

`check` and the precision horizon measured the attacked floor by a short leader-frame Monte
Carlo (agents/precision.py, measured_floor: 16 runs x 300 steps of the batched engine, fast
draws, the mean of the second half: one number with a few % of sampling error) before
agents/exact_floor.py gave it exactly. `floor_exact_s` times exact_floor(settle=False): the
steady-state Kalman gain, each distinct closure's MJLS built (27 modes, 32 states here), its
mean-square growth (the stability test) and its stationary second moment, per follower. The
settle step (the transient from x0 and P0, which the Monte Carlo does not give) is timed apart,
in the note. The machine is shared: the three calls take turns, REPEATS rounds after a warm-up,
and each keeps its best, so that a busy second slows one round of each, not one side.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from testudo.agents.exact_floor import exact_floor
from testudo.agents.precision import MEASURE_RUNS, MEASURE_STEPS, measured_floor
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import find_scenario, load_scenario

SCENARIO = "paper-example-1-robust"
REPEATS = 5


def _interleaved(calls: dict[str, Callable[[], Any]]) -> dict[str, tuple[float, Any]]:
    """Per call, (best time, result) over REPEATS rounds of all calls in turn."""
    out = {name: (float("inf"), fn()) for name, fn in calls.items()}  # warm-up: imports, caches
    for _ in range(REPEATS):
        for name, fn in calls.items():
            t = time.perf_counter()
            res = fn()
            out[name] = (min(out[name][0], time.perf_counter() - t), res)
    return out


def measure(ctx: Context) -> dict[str, Any]:
    """Both timings, once per bench run (cached in ctx)."""
    if "noise_floor" in ctx.cache:
        return ctx.cache["noise_floor"]
    sc = load_scenario(find_scenario(SCENARIO))
    t = _interleaved({
        "exact": lambda: exact_floor(sc, settle=False),
        "mc": lambda: measured_floor(sc),
        "settle": lambda: exact_floor(sc),
    })  # fmt: skip
    exact = t["exact"][1]
    ctx.cache["noise_floor"] = out = {
        "exact_s": t["exact"][0],
        "with_settle_s": t["settle"][0],
        "mc_s": t["mc"][0],
        "exact": exact.floor,
        "mc": t["mc"][1],
        "modes": exact.modes,
        "states": exact.states,
    }
    return out


def floor_exact_s(ctx: Context) -> Figure:
    """The exact noise floor's time, against the Monte Carlo it replaces.

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    m = measure(ctx)
    return Figure(
        value=m["exact_s"],
        unit="s",
        baseline=m["mc_s"],
        baseline_name=f"Monte Carlo {MEASURE_RUNS} x {MEASURE_STEPS}",
        ratio=m["exact_s"] / m["mc_s"],
        note=f"{SCENARIO}: exact {m['exact']:.5g} per follower, with the growth "
        f"({m['modes']} modes, {m['states']} states; {m['with_settle_s']:.3g} s with the "
        f"settle step), against the Monte Carlo's one number {m['mc']:.4g} (leader frame, "
        f"{MEASURE_RUNS} runs x {MEASURE_STEPS} steps, fast draws); best of {REPEATS} "
        "interleaved; target ratio < 1",
    )


def floor_mc_s(ctx: Context) -> Figure:
    """The time of the leader-frame Monte Carlo that the exact floor replaces.

    Args:
        ctx: the bench's context (its options and cached measurements).
    """
    m = measure(ctx)
    return Figure(
        value=m["mc_s"],
        unit="s",
        note=f"{SCENARIO}: the leader-frame Monte Carlo the exact floor replaces "
        f"({MEASURE_RUNS} runs x {MEASURE_STEPS} steps, the second half's mean)",
    )
