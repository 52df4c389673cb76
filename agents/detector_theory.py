"""What `testudo check` says of the [protocol] detector: its threshold and its real rate.

The nominal false-alarm rate is the scenario's `false_alarm`. The rate the test really has
differs: the output delay colours the measurement noise, so the filter (6) misjudges its own
innovations (closed form at age 1, age1_rates below), and packets older than
one step carry the sender's input changes. So the rate is also measured: MEASURE_RUNS seeded
runs of the scenario's DoS network (no deception) on the reference path, every tested packet
after BURN_IN steps (the filter's gain has settled by then).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.stats import chi2, ncx2

from testudo.agents.detector import ResidualModel
from testudo.agents.estimation import innovation_covariances
from testudo.agents.noise import Stream, TheoryKey, stream
from testudo.agents.simulate import StepRecord, run_once
from testudo.model.scenario import Scenario

MEASURE_RUNS = 4
MEASURE_STEPS = 200
BURN_IN = 30


def sigma_offset(model: ResidualModel, sigmas: float) -> np.ndarray:
    """An x^ offset of `sigmas` standard deviations of the age-1 residual, along its largest
    direction (delta^T Sigma_1^+ delta = sigmas^2)."""
    vals, vecs = np.linalg.eigh(model.step_cov)
    return sigmas * np.sqrt(vals[-1]) * vecs[:, -1]


def age1_rates(scenario: Scenario, offset: np.ndarray | None = None) -> dict[str, float]:
    """The test of an age-1 packet (its reference the sender's previous one), closed form.

    r = K nu(k) (+ an injected `offset` delta in the range of K), so g = |w + d|^2 with
    w = S^-1/2 nu and d = S^-1/2 K^+ delta. The filter believes nu ~ N(0, S); under the
    coloured noise of the output delay it is N(0, S_true) (testudo.agents.estimation), so w
    ~ N(0, L), L = S^-1/2 S_true S^-T/2. Returns the threshold, the nominal false-alarm rate,
    the true one and the rate with the offset (the non-central chi-square; with one output
    exact, with more a seeded Monte Carlo of 400,000 draws)."""
    model = ResidualModel.of(scenario)
    fa = scenario.detector.false_alarm
    S, S_true = innovation_covariances(scenario.dynamics)
    size = S.shape[0]
    thr = float(chi2.ppf(1.0 - fa, size))
    Wi = np.linalg.inv(np.linalg.cholesky(S))
    L = Wi @ S_true @ Wi.T
    vals, vecs = np.linalg.eigh(L)
    d = np.zeros(size) if offset is None else Wi @ np.linalg.pinv(model.K) @ offset
    if size == 1:
        lam = float(vals[0])
        true = float(chi2.sf(thr / lam, 1))
        hit = float(ncx2.sf(thr / lam, 1, float(d @ d) / lam)) if d.any() else true
    else:
        rng = stream(Stream.THEORY, scenario.run.seed, TheoryKey.AGE1_RATES)
        w = (rng.standard_normal((400_000, size)) * np.sqrt(vals)) @ vecs.T
        true = float(((w**2).sum(axis=1) > thr).mean())
        hit = float((((w + d) ** 2).sum(axis=1) > thr).mean())
    return {"threshold": thr, "nominal_false_alarm": fa, "true_false_alarm": true,
            "detection_rate": hit, "largest_variance_ratio": float(vals.max())}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class DetectorSummary:
    """What `testudo check` says of the [protocol] detector (its `detector` object in --json).

    Attributes:
        threshold_age1: the chi-square threshold of an age-1 packet's test.
        dof_age1: that test's degrees of freedom.
        nominal_false_alarm: the scenario's false_alarm.
        true_false_alarm_age1: the age-1 test's real false-alarm rate, closed form: the filter's
            innovations under the coloured noise of the output delay (age1_rates).
        measured_false_alarm: the share of tested packets rejected, over every age, in
            MEASURE_RUNS seeded runs of the DoS network after BURN_IN steps (None: none tested).
        measured_false_alarm_age1: the same over the age-1 packets only.
        measured_packets: the packets tested.
        measured_runs: the seeded runs measured (MEASURE_RUNS).
        measured_steps: each run's steps (at most MEASURE_STEPS).
    """

    threshold_age1: float
    dof_age1: int
    nominal_false_alarm: float
    true_false_alarm_age1: float
    measured_false_alarm: float | None
    measured_false_alarm_age1: float | None
    measured_packets: int
    measured_runs: int
    measured_steps: int

    def to_json(self) -> dict[str, float | int | None]:
        """The summary as plain JSON values, keys in field order (`check --json`'s detector)."""
        return dataclasses.asdict(self)


def detector_summary(scenario: Scenario) -> DetectorSummary | None:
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
    return DetectorSummary(
        threshold_age1=rates["threshold"],
        dof_age1=one.dof,
        nominal_false_alarm=rates["nominal_false_alarm"],
        true_false_alarm_age1=rates["true_false_alarm"],
        measured_false_alarm=alarms / tested if tested else None,
        measured_false_alarm_age1=alarms1 / tested1 if tested1 else None,
        measured_packets=tested,
        measured_runs=MEASURE_RUNS,
        measured_steps=sc.run.steps,
    )
