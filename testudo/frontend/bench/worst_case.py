"""The worst case's cost (agents/worst_case.py) on the two scenarios the issue names.

`worst_case_s` is the slower of testudo.worst_case on paper-example-1-robust and
formation-wedge: the blocks of the loop, the cycle search, the path-complete SDP's bisection
(Clarabel) and, where undecided, the memory-2 graph's. The baseline is the random attacker's
exact answer on the same scenarios (exact_floor(settle=False): the MJLS growth and floor), the
question the worst case asks for every schedule at once. The target is 60 s per scenario. The
note gives each scenario's CPU seconds as well (time.process_time): on a loaded machine the
wall time is mostly waiting for a core.
`--quick` times paper-example-1-robust alone, cycles up to QUICK_CYCLE, norms only (no SDP).
"""

from __future__ import annotations

import time

from testudo.agents.exact_floor import exact_floor
from testudo.agents.worst_case import worst_case
from testudo.frontend.bench.figure import Context, Figure
from testudo.model.scenario import find_scenario, load_scenario

SCENARIOS = ("paper-example-1-robust", "formation-wedge")
TARGET_S = 60.0
QUICK_CYCLE = 6


def worst_case_s(ctx: Context) -> Figure:
    """The slower scenario's worst case, against the exact floor of the same scenario."""
    rows = []
    quick = {"cycle_length": QUICK_CYCLE, "sdp": False} if ctx.quick else {}
    for name in SCENARIOS[:1] if ctx.quick else SCENARIOS:
        sc = load_scenario(find_scenario(name))
        t, cpu = time.perf_counter(), time.process_time()
        wc = worst_case(sc, **quick)
        spent, cpu = time.perf_counter() - t, time.process_time() - cpu
        t = time.perf_counter()
        exact_floor(sc, settle=False)
        rows.append((spent, time.perf_counter() - t, name, wc, cpu))
    spent, base, name, _, _ = max(rows, key=lambda r: r[0])
    said = "; ".join(f"{n}: {s:.3g} s ({c:.3g} s of CPU), {w.kind} (rho in [{w.rho_low:.5g}, "
                     f"{w.rho_up:.5g}], {w.method_up}, cycles up to {w.cycle_length_max})"
                     for s, _, n, w, c in rows)  # fmt: skip
    return Figure(
        value=spent,
        unit="s",
        baseline=base,
        baseline_name=f"exact floor of {name} (the random attacker)",
        ratio=spent / base if base > 0 else None,
        note=f"{said}; target < {TARGET_S:g} s each"
        + (" (quick: norms, short cycles)" if ctx.quick else ""),
    )
