"""What `testudo check` says of the [protocol] detector: its threshold and its real rate.

The nominal false-alarm rate is the scenario's `false_alarm`. The rate the test really has
differs: the output delay colours the measurement noise, so the filter (6) misjudges its own
innovations (closed form at age 1, testudo.agents.detector.age1_rates), and packets older than
one step carry the sender's input changes. So the rate is also measured: MEASURE_RUNS seeded
runs of the scenario's DoS network (no deception) on the reference path, every tested packet
after BURN_IN steps (the filter's gain has settled by then).
"""

from __future__ import annotations

import dataclasses

from testudo.agents.detector import ResidualModel, age1_rates
from testudo.agents.simulate import StepRecord, run_once
from testudo.scenario import Scenario

MEASURE_RUNS = 4
MEASURE_STEPS = 200
BURN_IN = 30


def detector_summary(scenario: Scenario) -> dict | None:
    """Threshold, nominal, closed-form and measured false-alarm rates (None: no detector)."""
    if scenario.detector.kind == "none":
        return None
    rates = age1_rates(scenario)
    one = ResidualModel.of(scenario).at(1)
    sc = scenario.dos_only()
    sc = dataclasses.replace(sc, detector=scenario.detector)
    sc = sc.with_overrides(steps=min(scenario.run.steps, MEASURE_STEPS))
    tested = alarms = tested1 = alarms1 = 0

    def hook(rec: StepRecord) -> None:
        nonlocal tested, alarms, tested1, alarms1
        for st in rec.states:
            for v in st.verdicts:
                if v.step < BURN_IN or v.statistic is None:
                    continue
                tested += 1
                alarms += not v.accepted
                if v.age == 1:
                    tested1 += 1
                    alarms1 += not v.accepted

    for r in range(MEASURE_RUNS):
        run_once(sc, run=r, on_step=hook)
    return {
        "threshold_age1": rates["threshold"],
        "dof_age1": one.dof,
        "nominal_false_alarm": rates["nominal_false_alarm"],
        "true_false_alarm_age1": rates["true_false_alarm"],
        "measured_false_alarm": alarms / tested if tested else None,
        "measured_false_alarm_age1": alarms1 / tested1 if tested1 else None,
        "measured_packets": tested,
        "measured_runs": MEASURE_RUNS,
        "measured_steps": sc.run.steps,
    }
