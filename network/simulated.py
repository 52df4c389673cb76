"""`simulate --record`: one in-process run written as the runtime's MCAP channels.

The simulator (testudo.agents.simulate) reports every step; this writes what the processes
of a `testudo run` would have published for it, on the same keys with the same messages:
packets, inboxes, the proxy's step record and the agents' states, and the recorder's derived
Foxglove channels (network/foxglove). The file reads back with testudo.analysis like any run.
"""

from __future__ import annotations

from pathlib import Path

from testudo.agents.precision import precision_horizon
from testudo.agents.simulate import StepRecord, Trajectory, run_once
from testudo.messages import Message, encode
from testudo.network import names
from testudo.network.foxglove import DerivedChannels
from testudo.network.mcap_log import McapLog
from testudo.network.proxy import inbox_record, step_record
from testudo.scenario import Scenario


def record_run(scenario: Scenario, path: str | Path, *, run_id: str = "sim") -> Trajectory:
    """Run once and write the runtime's MCAP channels to `path`."""
    dt_ns = round(scenario.run.dt * 1e9)
    info = {
        "run_id": run_id,
        "source": "simulate",
        "seed": scenario.run.seed,
        "steps": scenario.run.steps,
        "scenario_path": scenario.path,
        "precision_horizon": precision_horizon(scenario).step,  # as `testudo run` records it
    }
    link = scenario.attack.scope == "link"
    derived = DerivedChannels(scenario, run_id)  # the Foxglove channels, as the recorder's
    with McapLog(
        path, scenario_text=scenario.text, run_info=info, controller=scenario.controller
    ) as log:

        def on_step(rec: StepRecord) -> None:
            seq = iter(range(1 << 30))  # log times within a step keep the write order

            def write(key: str, msg: Message) -> None:
                t, data = rec.step * dt_ns + next(seq), encode(msg)
                log.write(key, data, t)
                for topic, more in derived.feed(key, data, t):
                    log.write(topic, more, t)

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
