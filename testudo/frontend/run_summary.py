"""The end-of-run summary's figures of a record, from the recorder's tally or from the record.

`testudo run` prints them when the run ends (testudo.frontend.run_report). They come from what
the recorder counted as it wrote (testudo.logformat.tally, in the record's metadata): the
launcher reads the file's summary section and no message, so its memory does not grow with
the steps. Only a record without a trustworthy tally (a restarted recorder, a file that was
not finished) is read, with the streamed reader (testudo.analysis.reader).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from testudo.agents.fate_table import NONE, FateTable
from testudo.agents.timing import late_rate
from testudo.analysis.reader import read_run
from testudo.logformat.mcap_log import segment_files
from testudo.logformat.tally import TALLY_METADATA, LatencyHistogram, file_metadata
from testudo.model.errors import RunFileError
from testudo.model.messages import State, decode, vector


@dataclasses.dataclass(frozen=True)
class RecordCounts:
    """What the end-of-run summary says of the record: complete steps, messages, the agents'
    z at the last complete step (A, n), and in real time the late rate, the missed steps, the
    overruns and the testbed's latency p50 and p99 (ms; None without stamps)."""

    steps: int
    messages: int
    z_last: np.ndarray
    late_rate: float | None
    missed: int
    period_ms: float | None
    overruns: int = 0
    testbed_ms_p50: float | None = None
    testbed_ms_p99: float | None = None


def counts_from_tally(out: Path, *, restarted: bool) -> RecordCounts | None:
    """The recorder's own counts, from the record's metadata (testudo.logformat.tally): no
    message is read. None when there are none to trust (the recorder was restarted, or its
    file was not finished, or its tally gave up) and the record must be read."""
    if restarted:
        return None
    files = segment_files(out)
    found = file_metadata(files[-1]) if files else None
    meta = None if found is None else found.get(TALLY_METADATA)
    if meta is None or json.loads(meta["complete_steps"]) is None:
        return None
    steps = json.loads(meta["complete_steps"])
    if steps == 0:
        raise RunFileError(f"{files[0]}: no complete step recorded (salvage found nothing usable)")
    states = sorted(decode(meta["last_states"].encode(), list[State]), key=lambda s: s.agent)
    timing = json.loads(found.get("run", {}).get("timing", "null"))
    realtime = isinstance(timing, dict) and timing.get("mode") == "realtime"
    passed, late = json.loads(meta["fates_passed"]), json.loads(meta["fates_late"])
    latency = LatencyHistogram.from_json(meta.get("testbed_latency", "{}"))
    return RecordCounts(
        steps=steps,
        messages=json.loads(meta["messages"]),
        z_last=vector([s.z for s in states]),
        late_rate=(late / passed if passed else 0.0) if realtime else None,
        missed=json.loads(meta["missed_steps"]),
        period_ms=timing["period_ms"] if realtime else None,
        overruns=json.loads(meta.get("overruns", "0")),
        testbed_ms_p50=latency.quantile_ms(50),
        testbed_ms_p99=latency.quantile_ms(99),
    )


def counts_from_record(out: Path) -> RecordCounts:
    """The same counts from the record itself (testudo.analysis.reader, streamed)."""
    data = read_run(out)
    timing = data.run_info.get("timing")
    rate, missed, period, overruns = None, 0, None, 0
    latency = LatencyHistogram()
    if isinstance(timing, dict) and timing.get("mode") == "realtime":
        fates, steps = data.fates, data.agent_steps  # columns (testudo.agents.fate_table)
        rate = late_rate(fates)
        for ns in testbed_ns_of(fates).tolist():
            latency.add(ns)
        missed = int(np.count_nonzero(steps.missed))
        overruns = int(np.count_nonzero(steps.overrun & ~steps.missed))
        period = timing["period_ms"]
    return RecordCounts(steps=data.steps, messages=data.messages, z_last=data.z[data.steps - 1],
                        late_rate=rate, missed=missed, period_ms=period, overruns=overruns,
                        testbed_ms_p50=latency.quantile_ms(50),
                        testbed_ms_p99=latency.quantile_ms(99))  # fmt: skip


def testbed_ns_of(fates: FateTable) -> np.ndarray:
    """The stamped packets' trips less the attack's hold, in record order (ns; as
    testudo.logformat.tally.testbed_ns each)."""
    f = fates
    stamped = (f.arrival_ns != NONE) & (f.proxy_in_ns != NONE) & (f.proxy_out_ns != NONE)
    stamped &= f.hold_ns != NONE
    return (f.arrival_ns - f.sent_ns - f.hold_ns)[stamped]
