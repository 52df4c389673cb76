"""`simulate --record`: one in-process run written as the runtime's MCAP channels.

The simulator (testudo.agents.simulate) reports every step; this writes what the processes
of a `testudo run` would have published for it, on the same keys with the same messages:
packets, inboxes, the proxy's step record and the agents' states, and the recorder's derived
Foxglove channels (testudo/logformat/foxglove.py). The file reads back with testudo.analysis
like any run.

`simulate --realtime --record` (:func:`record_realtime`) writes the same channels and the fates
of real time (testudo.agents.timing): every packet's PacketFate on agent/<receiver>/fate,
every agent step's AgentStep on agent/<agent>/timing, and in the "run" metadata the key
"timing" (mode, period_ms, deadline, late, clock).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

from testudo.agents.precision import precision_horizon
from testudo.agents.realtime import RealtimeStep, TimingSource, run_realtime
from testudo.agents.simulate import StepRecord, run_once
from testudo.agents.trajectory import Trajectory
from testudo.logformat import names
from testudo.logformat.foxglove import DerivedChannels
from testudo.logformat.mcap_log import McapLog
from testudo.logformat.tally import RecordTally
from testudo.model.messages import Message, PacketFate, encode
from testudo.model.scenario import Scenario
from testudo.network.proxy_records import inbox_record, step_record


def timing_metadata(scenario: Scenario, clock: str) -> dict[str, object]:
    """The run's timing (run metadata key "timing"): mode, period, deadline, late rule, clock."""
    run = scenario.run
    return {"mode": run.mode, "period_ms": run.dt * 1e3, "deadline": run.deadline,
            "late": run.late, "clock": clock}  # fmt: skip


def _run_info(scenario: Scenario, run_id: str, source: str) -> dict[str, object]:
    """The run's metadata (names.RUN_INFO's keys), as `testudo run` records it."""
    return {
        "run_id": run_id,
        "source": source,
        "seed": scenario.run.seed,
        "steps": scenario.run.steps,
        "scenario_path": scenario.path,
        "precision_horizon": precision_horizon(scenario).step,
    }


@contextlib.contextmanager
def _log(
    scenario: Scenario, path: str | Path, run_id: str, info: dict[str, object]
) -> Iterator[Callable[[str, bytes, int], None]]:
    """The run's MCAP log open, as put(key, data, t): a message written at log time t (ns)
    with the Foxglove channels derived from it, and tallied, as the recorder does."""
    derived = DerivedChannels(scenario, run_id)
    tally = RecordTally(run_id, len(scenario.agents))
    with McapLog(
        path,
        scenario_text=scenario.text,
        run_info=info,
        controller=scenario.controller,
        attackers=scenario.attack.plugin,
        tally=tally,
    ) as log:

        def put(key: str, data: bytes, t: int) -> None:
            log.write(key, data, t)
            for topic, more in derived.feed(key, data, t):
                log.write(topic, more, t)

        yield put


def record_run(scenario: Scenario, path: str | Path, *, run_id: str = "sim") -> Trajectory:
    """Run once and write the runtime's MCAP channels to `path`."""
    dt_ns = round(scenario.run.dt * 1e9)
    link = scenario.attack.scope == "link"
    with _log(scenario, path, run_id, _run_info(scenario, run_id, "simulate")) as put:

        def on_step(rec: StepRecord) -> None:
            seq = iter(range(1 << 30))  # log times within a step keep the write order

            def write(key: str, msg: Message) -> None:
                put(key, encode(msg), rec.step * dt_ns + next(seq))

            for i, p in rec.packets.items():
                write(names.packet(run_id, i), p)
            for b in rec.inboxes:
                write(names.inbox(run_id, b.receiver), inbox_record(rec.step, b, [], []))
            step = step_record(
                rec.decision, rec.inboxes, link=link, missing=[], in_flight=rec.in_flight
            )
            write(names.proxy_step(run_id), step)
            for r in rec.states:
                write(names.state(run_id, r.agent), r)

        return run_once(scenario, on_step=on_step)


def record_realtime(
    scenario: Scenario,
    path: str | Path,
    timing: TimingSource | None = None,
    *,
    run_id: str = "sim",
    source: str = "simulate --realtime",
) -> Trajectory:
    """One in-process real-time run (testudo.agents.realtime) written as a run's channels and
    its fates. `timing`: the fates to replay (None: the virtual-time model)."""
    dt_ns = round(scenario.run.dt * 1e9)
    info = _run_info(scenario, run_id, source)
    info["timing"] = timing_metadata(scenario, "virtual")
    link = scenario.attack.scope == "link"
    with _log(scenario, path, run_id, info) as put:
        at = [0, 0]  # (step, messages written in it): log times within a step keep the order

        def write(key: str, msg: Message, step: int) -> None:
            at[:] = [step, at[1] + 1] if at[0] == step else [step, 0]
            put(key, encode(msg), step * dt_ns + at[1])

        def fates(items: tuple[PacketFate, ...], step: int) -> None:
            for f in items:
                write(names.packet_fate(run_id, f.receiver), f, step)

        def on_step(rec: RealtimeStep) -> None:
            k = rec.step
            for i, p in rec.packets.items():
                write(names.packet(run_id, i), p, k)
            missing = sorted(set(range(len(scenario.agents))) - rec.packets.keys())
            for b in rec.inboxes:
                write(names.inbox(run_id, b.receiver), inbox_record(k, b, [], []), k)
            step = step_record(rec.decision, rec.offered, link=link, missing=missing)
            write(names.proxy_step(run_id), step, k)
            for r in rec.states:
                write(names.state(run_id, r.agent), r, k)
            fates(rec.timing.fates, k)
            for a in rec.timing.agents:
                write(names.agent_step(run_id, a.agent), a, k)

        return run_realtime(
            scenario, timing, on_step=on_step,
            on_finish=lambda left: fates(left, scenario.run.steps - 1),
        )  # fmt: skip
