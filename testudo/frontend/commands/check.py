"""`testudo check` (Theorem 1 for a scenario) and `testudo design` (gains that satisfy it)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.table import Table

from testudo.agents import attack_theory
from testudo.agents.witness import write_witness
from testudo.agents.worst_case import CYCLE_LENGTH, WorstCaseError
from testudo.analysis.timing import MeasuredNetwork
from testudo.api.check import COVERS
from testudo.api.check import check as check_scenario
from testudo.api.check import design as design_gains
from testudo.api.results import CheckReport
from testudo.api.tasks import open_executor
from testudo.frontend.commands.arg_types import ScenarioArg, as_flags
from testudo.model.attacker import plugin_line
from testudo.model.errors import ArgumentError
from testudo.model.messages import json_text


def _mat(M: np.ndarray) -> str:
    return np.array2string(np.asarray(M), precision=4, suppress_small=True, separator=", ")


def _cplx(zs: np.ndarray) -> str:
    parts = [f"{z.real:.4g}" if abs(z.imag) < 1e-9 else f"{z.real:.4g}{z.imag:+.4g}j" for z in zs]
    return "[" + ", ".join(parts) + "]"


def check(
    scenario: ScenarioArg, /, *, json: bool = False, run: Path | None = None,
    worst_case: bool = False, write_attack: Path | None = None, cycle_length: int = CYCLE_LENGTH,
) -> int:  # fmt: skip
    """Theorem 1 for a scenario: rho(A_x) and rho(A - K C_bar A), verdict, attack rates.

    The report (testudo.api.check) printed as JSON, or in three parts: Theorem 1 and its notes
    (_print_theorem), the figures (_figure_lines), the network and the worst case.

    Args:
        scenario: the scenario TOML file.
        json: print the report as JSON (keys B_bar, C_bar, rho_closed_loop, rho_observer,
            schur, attack_rate_nominal, attack_rate_effective, failures, attack_ms_growth,
            estimation: the observer's steady-state error as believed, actual and optimal,
            precision_horizon: the float64 horizon K of absolute coordinates, null when A is
            stable, precision: K with the floor it refers to and how that was obtained;
            floor_exact: the stationary E||z_i - z_0 - f_i||^2 under the attack (null where
            the exact method does not apply or the floor does not exist), with
            floor_exact_per_follower, floor_method ("exact" or the Monte Carlo used) and
            floor_measured; with fault models also attack_models (each model's closed forms),
            attack_ms_growth_exact (Markov jump linear system, or null) and
            budget_greedy_growth; detector: null, or the [protocol] detector's threshold at
            age 1, nominal, closed-form true and measured false-alarm rates).
        run: a recorded run (RUN.mcap) of this scenario: also Theorem 1 and the attack rates
            with the loss rate and the bursts its network really gave (JSON key network).
        worst_case: also the worst attack with bursts of at most d: bounds rho_low and rho_up
            on the noise-free loop's growth over every admissible schedule, the schedule
            that attains rho_low, and the verdict (JSON key worst_case; docs/worst-case.md).
        write_attack: with the worst case, write its witness to this TOML file: the scenario
            with an [[attack.schedule]] in place of its random attack (JSON key
            worst_case.written).
        cycle_length: with the worst case, the longest periodic schedule its lower bound
            searches (L; JSON key worst_case.cycle_length_max: the length searched in full).
    """
    with as_flags():
        report = check_scenario(
            scenario, run=run, worst_case=worst_case or bool(write_attack),
            cycle_length=cycle_length,
        )  # fmt: skip
        if write_attack is not None and report.worst_case is not None:
            try:
                write_witness(report.scenario, report.worst_case, write_attack)
            except WorstCaseError as exc:
                raise ArgumentError(str(exc)) from None
    if json:
        out = report.to_dict()
        if write_attack is not None:
            out["worst_case"]["written"] = str(write_attack)
        print(json_text(out))
        return 0
    con = Console(highlight=False, soft_wrap=True)
    _print_theorem(con, report)
    for line in _figure_lines(report):
        con.print(line)
    if report.network is not None:
        for line in _network_lines(report.network):
            con.print(line)
    if report.worst_case is not None:
        for line in worst_case_lines(report.worst_case.to_dict()):
            con.print(line)
        if write_attack is not None:
            con.print(f"  wrote the witness to {write_attack}")
    return 0


def _print_theorem(con: Console, report: CheckReport) -> None:
    """check's first part: Theorem 1's table and verdict, and the notes on what it covers."""
    sc, res = report.scenario, report.theorem
    t = Table(title=f"Theorem 1: {sc.name}", show_header=False)
    t.add_column("quantity")
    t.add_column("value")
    t.add_row("B_bar = A^-h1 B", _mat(res.B_bar))
    t.add_row("C_bar = C A^-h2", _mat(res.C_bar))
    t.add_row("|eig(A)|", _cplx(res.abs_eig_A))
    t.add_row("eig(L + diag(b))", _cplx(res.eig_interaction))
    t.add_row("rho(A_x)", f"{res.rho_closed_loop:.6g}")
    t.add_row("K (steady-state Kalman)", "-" if res.K is None else _mat(res.K))
    t.add_row("rho(A - K C_bar A)", f"{res.rho_observer:.6g}")
    t.add_row(
        "attack rate",
        f"nominal alpha = {res.attack_rate_nominal:.4g}, effective "
        f"{res.attack_rate_effective:.4g} (runs capped at d = {res.max_burst})",
    )
    con.print(t)
    if res.schur:
        con.print("verdict: [green]Schur[/green]: both conditions of Theorem 1 hold")
    else:
        con.print("verdict: [red]NOT Schur[/red]: Theorem 1 does not apply")
        for f in res.failures:
            con.print(f"  - {f}")
    if sc.controller is not None:
        con.print(f"note: Theorem 1 and the growth figures are of the {COVERS}; the scenario's "
                  f"controller {sc.controller.name} is not covered (simulate it)")  # fmt: skip
    for line in attack_theory.rate_lines(sc):
        con.print(line)
    for p in sc.attack.plugin:
        con.print(f"note: {plugin_line(p)}; Theorem 1's rates and the growth figures leave it "
                  "out (simulate it)", markup=False)  # fmt: skip
    if sc.run.realtime:
        con.print("note: real-time mode: these figures leave the latency and stall attacks out; "
                  "`check --run RUN.mcap` takes the losses a run really had")  # fmt: skip


def _figure_lines(report: CheckReport) -> list[str]:
    """check's second part: the growth under attack, the observer's gap, the floor, the
    precision horizon and the detector, one line each (those the report has)."""
    growth, exact, greedy = report.growth, report.exact_growth, report.greedy_growth
    gap, horizon, d = report.estimation, report.horizon, report.detector
    lines = []
    if growth is not None:
        verdict = "grows (not mean-square stable)" if growth >= 1 else "decays"
        what = (
            "every attack of the file" if report.scenario.attack.models else "the Bernoulli attack"
        )
        lines.append(
            f"under {what} (noise-free Monte Carlo, perfect estimates) the RMS "
            f"consensus error changes by x{growth:.4f} per step: it {verdict}"
        )
    if exact is not None:
        lines.append(
            f"exact (Markov jump linear system over the attack chains): x{exact:.4f} per step"
        )
    if greedy is not None:
        lines.append(f"budget models attacking greedily (their worst case): x{greedy:.4f} per step")
    if gap is not None:
        lines.append(
            f"observer (6), steady state E||z - x^||^2: believes {gap.believed:.4g}, actually "
            f"{gap.actual:.4g} (coloured noise of the output delay), optimal {gap.optimal:.4g} "
            f"(+{100 * gap.excess:.2f} % for the paper's filter)"
        )
    lines.append(floor_line(report.figures))
    if horizon.step is None:
        lines.append(f"float64 precision horizon: none (rho(A) = {horizon.rho_A:.4g})")
    else:
        lines.append(
            f"float64 precision horizon: step {horizon.step}: from there the rounding of the "
            f"absolute states (eps |x_0(k)|, rho(A) = {horizon.rho_A:.4g}) exceeds 1 % of the "
            f"RMS floor {horizon.floor:.4g} ({horizon.note}); absolute-frame results past it "
            "are rounding: use `simulate --frame leader` (the default) for long horizons"
        )
    if d is not None:
        lines.append(
            f"chi2 detector: threshold {d.threshold_age1:.4g} (age 1, {d.dof_age1} dof); "
            f"false-alarm rate nominal {d.nominal_false_alarm:.4g}, true at age 1 "
            f"{d.true_false_alarm_age1:.4g} (closed form, the filter's real innovations), "
            f"measured {d.measured_false_alarm:.4g} over {d.measured_packets} tested "
            f"packets ({d.measured_runs} seeded runs of {d.measured_steps} steps, this "
            f"DoS; age 1 only: {d.measured_false_alarm_age1:.4g})"
        )
    return lines


def worst_case_lines(w: dict) -> list[str]:
    """The worst case beside Theorem 1 and the random attacker, a few lines."""
    wit = w["witness"]
    key = "receiver" if wit["scope"] == "receiver" else "link"
    hits = "; ".join(f"{key} {r[key]} at steps {r['steps']}" for r in wit["attacked"])
    th = w["theorem1"]
    bern = w["bernoulli_growth"]
    random = "not exact here" if bern is None else f"RMS error x{bern:.6g} per step (exact MJLS)"
    lines = [
        f"worst case, every schedule with bursts of at most {w['max_burst']}"
        + "".join(f", within {b}" for b in w.get("budgets", ()))
        + f": rho in "
        f"[{w['rho_low']:.6g}, {w['rho_up']:.6g}] (upper bound by {w['method_up']}; cycles up "
        f"to {w['cycle_length_max']} searched in full; largest block {w['modes']} modes x "
        f"{w['states']} states; {w['seconds']:.3g} s)",
        f"  verdict: {w['verdict']}",
        f"  witness, period {wit['period']}: " + (hits or "no attack"),
        f"  beside it: Theorem 1 {'holds' if th['schur'] else 'fails'} (rho(A_x) = "
        f"{th['rho_closed_loop']:.6g}, rho(A - K C_bar A) = {th['rho_observer']:.6g}); the "
        f"random attacker: {random}",
    ]
    f = w["floor"]
    if f is not None:
        rnd = (
            "not exact here"
            if f["random_ms_error"] is None
            else (f"{f['random_ms_error']:.6g} (exact)")
        )
        lines.append(
            f"  with noise, E||z_i - z_0 - f_i||^2 at step {f['horizon']}: worst schedule "
            f"{f['ms_error']:.6g} ({f['method']}), the random attacker {rnd}"
        )
    if w["note"]:
        lines.append(f"  note: {w['note']}")
    return lines


def _network_lines(n: MeasuredNetwork) -> list[str]:
    g = n.attack_ms_growth
    grow = "" if g is None else f"; RMS error x{g:.4f} per step ({'grows' if g >= 1 else 'decays'})"
    return [
        f"the network of {n.run[0]} ({n.mode}): loss rate {n.loss_rate:.4g} (receiver "
        f"{n.worst_receiver}, attack plus late), longest burst {n.longest_burst} against "
        f"d = {n.burst_bound}: effective rate {n.attack_rate_effective:.4g} (the file's "
        f"{n.attack_rate_effective_file:.4g}){grow}",
        *n.sentences,
    ]


def floor_line(f: dict) -> str:
    """The noise floor under the attack, exact beside measured, in one line."""
    measured = "-" if f["floor_measured"] is None else f"{f['floor_measured']:.4g}"
    if f["floor_method"] != "exact":
        return (f"noise floor E||z_i - z_0 - f_i||^2: measured {measured} ({f['floor_method']}), "
                f"not exact: {f['floor_exact_reason']}")  # fmt: skip
    if f["floor_exact"] is None:
        return f"noise floor: none, exact: {f['floor_exact_reason']}"
    per = ", ".join(f"{v:.4g}" for v in f["floor_exact_per_follower"])
    return (
        f"noise floor E||z_i - z_0 - f_i||^2: exact {f['floor_exact']:.6g} (per follower "
        f"{per}; within 1 % from step {f['floor_exact_settle_step']}), measured {measured} "
        "(leader-frame Monte Carlo)"
    )


def design(
    scenario: ScenarioArg,
    /,
    *,
    json: bool = False,
    write: Path | None = None,
    attacks: bool = False,
    frame: Literal["auto", "absolute", "leader"] = "auto",
    objective: Literal["growth", "floor"] = "growth",
    workers: int | None = None,
    dask: str | None = None,
) -> int:
    """One common controller gain for all followers that makes A_x of Theorem 1 Schur.

    Exit status 1 when no common gain is found (the report says why).

    Args:
        scenario: the scenario TOML file.
        json: print the result as JSON (keys gains, rho_closed_loop, consensusable, ...).
        write: save a copy of the scenario with the designed gains to this TOML file.
        attacks: attack-aware design instead: per-follower gains minimising the exact
            mean-square growth under the file's Bernoulli DoS, starting from the common gain
            (JSON keys gains, rho_closed_loop, ms_growth, stable, ...); exit status 1 when the
            result is not mean-square stable. See docs/robust-design.md.
        frame: with --attacks, the frame of the Monte Carlo that checks a stable result (JSON
            key simulated: the floor the gains leave and the verdict by growth rate over
            max(steps, 1000) steps): "absolute", "leader" or "auto" (leader when rho(A) > 1).
        objective: with --attacks, what the gains minimise: "growth" (the noise-free loop's
            exact mean-square growth) or "floor" (the exact stationary noise floor under the
            attack; JSON keys floor_exact, start_floor_exact).
        workers: with --attacks, search each follower group's gains on N local processes (0:
            every core); the same gains, bit for bit (docs/studies.md).
        dask: with --attacks, search them on the Dask scheduler at this address
            (tcp://HOST:PORT; needs `pip install testudo[dask]`).
    """
    with as_flags(), open_executor(workers, dask) as executor:
        result = design_gains(scenario, attacks=attacks, frame=frame, write=write,
                              objective=objective, executor=executor)  # fmt: skip
    out, sc, res = result.to_dict(), result.scenario, result.result
    if attacks:
        return _print_attacks(out, sc, res, json=json, write=write)
    if json:
        print(json_text(out))
    else:
        con = Console(highlight=False, soft_wrap=True)
        con.print(f"design for {sc.name}: {res.reason}")
        if res.consensusable:
            con.print(f"  common gain G = {_mat(res.gains[0])} (every follower)")
            con.print(
                f"  from the Riccati gain K = {_mat(res.lqr_gain)} with Q_w = "
                f"{res.state_weight:g} I, scaled by c = {res.scale:.4g}"
            )
        con.print(
            f"  prod |unstable eig(A)| = {res.mahler_measure:.4g}; eig(L + diag(b)) = "
            f"{_cplx(res.eig_interaction)}"
        )
        if res.consensusable and write is not None:
            con.print(f"  wrote {write}")
        elif write is not None:
            con.print(f"  nothing written to {write}")
    return 0 if res.consensusable else 1


def _print_attacks(out: dict, sc, res, *, json: bool, write: Path | None) -> int:
    if json:
        print(json_text(out))
    else:
        con = Console(highlight=False, soft_wrap=True)
        con.print(f"attack-aware design for {sc.name}: {res.reason}")
        for i, G in enumerate(res.gains, start=1):
            con.print(f"  G_{i} = {_mat(G)}")
        groups = ", ".join(
            f"{list(g)}: x{v:.4g}" for g, v in zip(res.groups, res.group_ms_growth, strict=True)
        )
        con.print(f"  per follower group, E||e||^2 per step: {groups}")
        if res.objective == "floor":
            start = "none" if res.start_floor is None else f"{res.start_floor:.4g}"
            end = "none" if res.floor is None else f"{res.floor:.4g}"
            con.print(f"  exact noise floor: {end} (from {start} at the start gains)")
        sim = out["simulated"]
        if sim is not None:
            said = (
                "diverges" if sim["diverged"] else f"settles at a floor of {sim['noise_floor']:.4g}"
            )
            lost = sim["precision_lost_from"]
            con.print(
                f"  Monte Carlo ({sim['runs']} x {sim['steps']} steps, {sim['frame']} frame): "
                + said
                + ("" if lost is None else f" (steps before {lost}; precision lost from there)")
            )
        if res.stable and write is not None:
            con.print(f"  wrote {write}")
        elif write is not None:
            con.print(f"  nothing written to {write}")
    return 0 if res.stable else 1
