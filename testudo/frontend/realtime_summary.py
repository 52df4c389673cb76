"""The end of `testudo run --realtime`: one line of what the testbed itself did, and one
warning when the run asked for a resolution finer than that.

The testbed's latency is each packet's trip less the attack's hold (testudo.analysis.hops),
counted by the recorder as it writes (testudo.logformat.tally), so the record is not read again. A
latency attack of a few milliseconds, or a deadline window, below twice the testbed's own p99
cannot be told apart from the testbed's noise in that run: the warning says so, once.
"""

from __future__ import annotations

from testudo.frontend.run_summary import RecordCounts
from testudo.model.scenario import Scenario

RESOLUTION = 2.0  # warn when an attack's ms or the deadline window is under this x the p99


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3g} ms"


def summary_line(counts: RecordCounts) -> str:
    """`  real time at P ms: testbed latency p50 .., p99 .., late rate .., N overruns, M agent
    steps missed`: the run's one line, from the record's counts (testudo.frontend.run_summary:
    the latency quantiles to about 0.5 %, testudo.logformat.tally.LatencyHistogram)."""
    return (
        f"  real time at {counts.period_ms:g} ms: testbed latency p50 "
        f"{_ms(counts.testbed_ms_p50)}, p99 {_ms(counts.testbed_ms_p99)}, "
        f"late rate {counts.late_rate:.3f}, {counts.overruns} overruns, "
        f"{counts.missed} agent steps missed"
    )


def resolution_warning(sc: Scenario, period_ms: float, p99_ms: float | None) -> str | None:
    """The one warning when a latency attack's mean ms, or the deadline's window (deadline x
    period), is under RESOLUTION x the testbed's p99 latency of this run; None otherwise."""
    if p99_ms is None:
        return None
    floor = RESOLUTION * p99_ms
    small = [f"the deadline window {sc.run.deadline * period_ms:g} ms"] if (
        sc.run.deadline * period_ms < floor) else []  # fmt: skip
    small += [f"{m.name}'s {m.mean:g} ms" for m in sc.attack.latency if 0 < m.mean < floor]
    if not small:
        return None
    return (
        f"testudo run: warning: {' and '.join(small)} under {RESOLUTION:g} x this run's testbed "
        f"p99 latency ({p99_ms:.3g} ms): the testbed's own noise is of the same size"
    )
