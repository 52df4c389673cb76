"""testudo.check (Theorem 1 for a scenario) and testudo.design (gains that satisfy it).

Theorem 1 of the paper: the closed loop (10) is stable when A_x (built from B_bar = A^-h1 B
of (3)-(5)) and the observer A - K C_bar A of (6) are both Schur; beyond it, the mean-square
growth of the consensus error under the file's attacks, the observer's steady-state error,
the float64 precision horizon and the chi2 detector's false-alarm rates.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np

from testudo.agents import attack_theory
from testudo.agents.batched import Frame, simulate_batch
from testudo.agents.design import design_common_gain, write_designed
from testudo.agents.detector_theory import detector_summary
from testudo.agents.estimation import estimation_gap
from testudo.agents.exact_floor import exact_floor
from testudo.agents.measures import judge, noise_floor
from testudo.agents.precision import floor_summary, precision_horizon
from testudo.agents.robust_design import design_attack_aware, write_robust
from testudo.agents.theory import attacked_growth, check_theorem1
from testudo.agents.worst_case import CYCLE_LENGTH, WorstCase, WorstCaseError
from testudo.agents.worst_case import worst_case as worst_case_bounds
from testudo.agents.worst_floor import FLOOR_HORIZON, worst_floor
from testudo.analysis.reader import read_run
from testudo.analysis.timing import measured_network
from testudo.api.results import CheckReport, Design, SimulatedCheck
from testudo.api.simulate import as_scenario, resolve_frame
from testudo.api.tasks import check_executor, study_threads, task_mapper
from testudo.model.attacker import plugin_figures
from testudo.model.errors import ArgumentError, CoverageError
from testudo.model.scenario import Scenario

CHECK_RUNS = 100  # runs of the Monte Carlo that checks an attack-aware design
COVERS = "built-in protocol (9) with the file's gains"  # what every figure of `check` is about


def check(
    scenario: Scenario | str | Path,
    *,
    run: str | Path | None = None,
    worst_case: bool = False,
    cycle_length: int = CYCLE_LENGTH,
) -> CheckReport:
    """Theorem 1 for a scenario: rho(A_x) and rho(A - K C_bar A), verdict, attack rates.

    The figures (`to_dict()`, as `testudo check --json`): B_bar, C_bar, rho_closed_loop,
    rho_observer, schur, attack_rate_nominal, attack_rate_effective, failures,
    attack_ms_growth, estimation (the observer's steady-state error as believed, actual and
    optimal), precision_horizon (the float64 horizon K of absolute coordinates, null when A is
    stable), precision (K with the floor it refers to and how that was obtained); floor_exact
    (the stationary E||z_i - z_0 - f_i||^2 under the attack, null where the exact method does
    not apply or the floor does not exist), with floor_exact_per_follower, floor_method
    ("exact" or the Monte Carlo used) and floor_measured; with fault models also attack_models
    (each model's closed forms), attack_ms_growth_exact (Markov jump linear system, or null)
    and budget_greedy_growth; detector: null, or the [protocol] detector's threshold at age 1,
    nominal, closed-form true and measured false-alarm rates.
    With `run` (a recorded RUN.mcap of this scenario), also `network`: Theorem 1 and the attack
    rates with the loss rate and the bursts that run's network really gave. With
    `worst_case`, also `worst_case`: testudo.worst_case(scenario, cycle_length=...).to_dict().
    """
    sc = as_scenario(scenario)
    if cycle_length < 1:
        raise ArgumentError(f"cycle_length: must be at least 1, got {cycle_length}")
    worst = _worst_case(sc, cycle_length) if worst_case else None
    network = None if run is None else measured_network(read_run(run))
    res = check_theorem1(sc)
    # Beyond Theorem 1: does the loop stay mean-square stable under the attack?
    models = sc.attack.models
    if models:
        growth = attack_theory.attacked_growth(sc)
        exact = attack_theory.exact_growth(sc)
        greedy = attack_theory.attacked_growth(sc, greedy=True) if sc.attack.budget else None
    else:
        growth = attacked_growth(sc) if sc.attack.probability > 0 else None
        exact = greedy = None
    gap = estimation_gap(sc.dynamics) if res.rho_observer < 1 else None
    floor = exact_floor(sc)  # one solve for the horizon and the report
    horizon = precision_horizon(sc, exact=floor)
    return CheckReport(
        scenario=sc,
        theorem=res,
        growth=growth,
        exact_growth=exact,
        greedy_growth=greedy,
        estimation=gap,
        horizon=horizon,
        detector=detector_summary(sc),
        floors=floor_summary(sc, exact=floor),
        covers=COVERS if sc.controller is None else f"{COVERS}, not {sc.controller.name}",
        attack_models=tuple(attack_theory.model_rates(sc)) if models else None,
        # users' attackers: not in the closed forms (simulate them)
        attackers=tuple(plugin_figures(p) for p in sc.attack.plugin) if sc.attack.plugin else None,
        network=network,
        worst_case=worst,
    )


def worst_case(scenario: Scenario | str | Path, *, cycle_length: int = CYCLE_LENGTH) -> WorstCase:
    """The worst attack with bursts of at most d: bounds on the growth of the noise-free
    attacked loop over every admissible schedule, the schedule that attains the lower one,
    and the verdict beside Theorem 1's and the random attacker's (docs/worst-case.md).

    Args:
        scenario: a Scenario, a scenario file or a shipped scenario's name.
        cycle_length: L, the longest periodic schedule the lower bound searches.

    Returns:
        A WorstCase: rho_low, rho_up, method_up, witness, verdict, ...; its `to_dict()` is
        `testudo check --worst-case --json`'s `worst_case` object.

    Raises:
        ArgumentError: one line, where the worst case is unbounded (no burst bound) or the
            loop is beyond the method (its modes, states and limits named).
    """
    if cycle_length < 1:
        raise ArgumentError(f"cycle_length: must be at least 1, got {cycle_length}")
    return _worst_case(as_scenario(scenario), cycle_length)


def _worst_case(sc: Scenario, cycle_length: int = CYCLE_LENGTH) -> WorstCase:
    """The bounds, and the finite-horizon worst with noise at min(run.steps, FLOOR_HORIZON)."""
    try:
        wc = worst_case_bounds(sc, cycle_length=cycle_length)
    except WorstCaseError as exc:
        raise ArgumentError(f"worst_case: {sc.path}: {exc}") from None
    try:
        floor = worst_floor(sc, min(sc.run.steps, FLOOR_HORIZON))
    except WorstCaseError as exc:  # the bounds stand; the floor says why it is missing
        note = "; ".join(x for x in (wc.note, f"floor: {exc}") if x)
        return dataclasses.replace(wc, note=note)
    return dataclasses.replace(wc, floor=floor)


def design(
    scenario: Scenario | str | Path,
    *,
    attacks: bool = False,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    write: Path | None = None,
    objective: Literal["growth", "floor"] = "growth",
    executor: cf.Executor | None = None,
) -> Design:
    """Gains that make A_x of Theorem 1 Schur: one common gain for all followers, or with
    `attacks` per-follower gains minimising the exact mean-square growth under the file's
    Bernoulli DoS or [[attack.markov]] models (docs/robust-design.md).

    Args:
        scenario: a Scenario, a scenario file or a shipped scenario's name.
        attacks: the attack-aware design instead of the common gain.
        frame: with `attacks`, the frame of the Monte Carlo that checks a stable result
            (figure `simulated`: the floor the gains leave and the verdict by growth rate over
            max(steps, 1000) steps): "absolute", "leader" or "auto" (leader when rho(A) > 1).
        write: save a copy of the scenario with the designed gains to this TOML file (only
            when `ok`; figures `written` and `written_name`).
        objective: with `attacks`, what the gains minimise: "growth" (the noise-free loop's
            exact mean-square growth) or "floor" (the exact stationary noise floor under the
            attack; figures floor_exact, start_floor_exact).
        executor: with `attacks` and the growth objective, search each follower group's
            gains as a task on this concurrent.futures.Executor (a ProcessPoolExecutor, a Dask
            client's get_executor(), an MPIPoolExecutor; None: serial); the same gains, bit
            for bit. The common gain and the floor objective are one search: serial.

    Returns:
        A Design: `gains` (followers, m, n), `ok`, and the figures of `testudo design --json`.
    """
    check_executor(executor)
    sc = as_scenario(scenario)
    if attacks:
        mapper = None if executor is None else task_mapper(executor, "design")
        with study_threads():  # one BLAS thread, as on every worker (testudo.api.tasks)
            return _design_attacks(sc, write=write, frame=resolve_frame(sc, frame),
                                   objective=objective, mapper=mapper)  # fmt: skip
    res = design_common_gain(sc)
    written = None
    if res.consensusable and write is not None:
        written = write_designed(sc, list(res.gains), write)
    return Design(scenario=sc, gains=_stack(sc, res.gains), ok=res.consensusable, result=res,
                  written=None if written is None else write,
                  written_name=None if written is None else written.name)  # fmt: skip


def _stack(sc: Scenario, gains: tuple[np.ndarray, ...] | list[np.ndarray]) -> np.ndarray:
    if not len(gains):  # no common gain found: no gains at all
        return np.empty((0, sc.dynamics.m, sc.dynamics.n))
    return np.stack([np.asarray(G, dtype=float) for G in gains])


def simulated_check(sc: Scenario, gains: tuple[np.ndarray, ...], frame: Frame) -> SimulatedCheck:
    """The designed gains in a Monte Carlo of CHECK_RUNS runs (fast draws): floor and verdict.

    Args:
        sc: the scenario designed for.
        gains: one designed gain per follower.
        frame: the frame of the runs.
    """
    agents = (
        sc.agents[0],
        *(dataclasses.replace(a, gain=G) for a, G in zip(sc.agents[1:], gains, strict=True)),
    )
    cell = dataclasses.replace(sc.dos_only(), agents=agents)  # the DoS-only network
    cell = cell.with_overrides(steps=max(sc.run.steps, 1000))
    with np.errstate(over="ignore", invalid="ignore"):
        ms = simulate_batch(cell, CHECK_RUNS, draws="fast", frame=frame).ms.mean(axis=0)
    horizon = precision_horizon(cell).step if frame == "absolute" else None
    verdict = judge(ms, horizon, frame)
    floor = noise_floor(ms[: verdict["valid_steps"]])
    return SimulatedCheck(frame=frame, runs=CHECK_RUNS, steps=cell.run.steps, noise_floor=floor,
                          **verdict)  # fmt: skip


def _design_attacks(
    sc: Scenario, *, write: Path | None, frame: Frame, objective: str = "growth", mapper=None
) -> Design:
    if sc.attack.probability <= 0 and not sc.attack.markov:
        raise ArgumentError(
            f"attacks: {sc.path} has no Bernoulli attack (attack.probability = 0) and no "
            "[[attack.markov]] model"
        )
    try:
        res = design_attack_aware(sc, objective=objective, mapper=mapper)
    except CoverageError as exc:  # a scenario the exact attacked growth does not cover
        raise ArgumentError(f"attacks: {exc}") from exc
    simulated = simulated_check(sc, res.gains, frame) if res.stable else None
    written = write_robust(sc, res, write).name if res.stable and write is not None else None
    return Design(scenario=sc, gains=_stack(sc, res.gains), ok=bool(res.stable), result=res,
                  simulated=simulated, written=None if written is None else write,
                  written_name=written)  # fmt: skip
