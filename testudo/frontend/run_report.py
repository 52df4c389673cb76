"""What `testudo run` prints when it ends: where the record is, the steps and messages it
holds, in real time the testbed's line and its warnings, each receiver's attack rate, and the
consensus error at the last step.

The figures come from the recorder's tally in the record's metadata, or from the record when
there is none to trust (testudo/frontend/run_summary.py); the run's own progress (the first
and last step's times, the proxy's summary, the precision horizon) from the launcher's Run
(testudo/frontend/run_processes.py).
"""

from __future__ import annotations

import sys

from testudo.agents.measures import consensus_error, offsets_of
from testudo.frontend import run_summary
from testudo.frontend.realtime_summary import resolution_warning, summary_line
from testudo.frontend.run_processes import Run
from testudo.model.errors import RunFileError

LATE_WARN = 0.10  # real time: run warns once when the late rate passes this


def late_warning(rate: float, period_ms: float) -> str:
    """The one warning of a real-time run whose late rate passed LATE_WARN."""
    return (
        f"testudo run: warning: {100 * rate:.0f} % of the packets were late at a period of "
        f"{period_ms:g} ms (over {100 * LATE_WARN:.0f} %): the period is short for this "
        "machine, or a latency attack is on; `testudo analyze` says which links"
    )


def print_summary(run: Run) -> None:
    """What the record holds: the recorder's tally in its metadata (the record is read only
    when there is none, e.g. after a restarted recorder)."""
    print(f"run {run.run_id}: {run.out / 'run.mcap'}")
    try:
        restarted = any(c.role == "recorder" and c.restarts for c in run.children)
        tally = run_summary.counts_from_tally(run.out, restarted=restarted)
        counts = tally or run_summary.counts_from_record(run.out)
    except RunFileError as exc:
        print(f"  steps completed: none of {run.sc.run.steps} ({exc})")
        return
    rate = ""
    first, last = run.first_step, run.last_step
    if first is not None and last is not None and last > first:
        rate = f", {(counts.steps - 1) / (last - first):.0f} steps/s after start-up"
    print(f"  steps completed: {counts.steps} of {run.sc.run.steps}{rate}")
    print(f"  messages recorded: {counts.messages}")
    if counts.late_rate is not None:
        period_ms = counts.period_ms
        print(summary_line(counts))
        if counts.late_rate > LATE_WARN:
            print(late_warning(counts.late_rate, period_ms), file=sys.stderr, flush=True)
        finer = resolution_warning(run.sc, period_ms, counts.testbed_ms_p99)
        if finer is not None:
            print(finer, file=sys.stderr, flush=True)
    if run.summary:
        models = run.sc.attack.models
        for r, a in run.summary.receivers.items():
            bern = f"nominal {a.nominal:.3f}, effective {a.effective:.3f}, "
            print(f"  agent {r}: attack rate {'' if models else bern}measured "
                  f"{a.measured:.3f}, longest burst {a.longest_burst}")  # fmt: skip
        if models:
            names = ", ".join(m.name for m in models)
            print(f"  fault models {names}: `testudo analyze` compares each with its law")
    k = counts.steps - 1
    error = float(consensus_error(counts.z_last, offsets_of(run.sc)))
    lost = (
        ""
        if run.horizon is None or k < run.horizon
        else f" (precision lost from step {run.horizon})"
    )
    print(f"  consensus error at step {k}: {error:.4g}{lost}")
