"""The status panel: run id, step and time, pace, Theorem 1 verdict, attack rates and states.

The nominal attack rate is alpha; the effective one is the stationary share of attacked steps
of Bernoulli(alpha) with runs capped at d (testudo.agents.dos.effective_attack_rate), shown
next to the share measured over the steps the dashboard holds.
"""

from __future__ import annotations

import numpy as np

from testudo.agents.dos import effective_attack_rate
from testudo.agents.precision import precision_horizon
from testudo.agents.theory import check_theorem1
from testudo.dashboard.sentences import command_sentence
from testudo.dashboard.store import Snapshot
from testudo.model.controller import describe
from testudo.model.scenario import Scenario


def theorem1_verdict(scenario: Scenario) -> str:
    """Theorem 1 for the scenario (testudo.agents.theory.check_theorem1)."""
    check = check_theorem1(scenario)
    rho = f"rho(A_x) {check.rho_closed_loop:.3f}, rho(observer) {check.rho_observer:.3f}"
    verdict = f"holds ({rho})" if check.schur else f"fails ({rho})"
    if scenario.controller is not None:  # the theorem speaks of (9) with the file's gains
        verdict += f" for the built-in (9), not for {scenario.controller.name}"
    return verdict


def horizon_step(scenario: Scenario) -> int | None:
    """The float64 precision horizon K of the run's absolute states (None: A is stable)."""
    return precision_horizon(scenario).step


def render_status(
    scenario: Scenario,
    run_id: str,
    snap: Snapshot,
    *,
    verdict: str,
    alpha: float,
    max_burst: int,
    modes: dict[int, str],
    clock: str,
    pace_hz: float | None,
    precision_horizon: int | None = None,
) -> str:
    """The panel's markdown; past `precision_horizon` (agents/precision.py) it says that the
    absolute states have lost the digits of the consensus error."""
    k = snap.latest_step
    t = f"{k * scenario.run.dt:.2f} s" if k >= 0 else "-"
    eff_s = f"{effective_attack_rate(alpha, max_burst):.3f}"
    seen = snap.has_proxy
    measured = float(snap.attacked[seen, 1:].mean()) if seen.any() else float("nan")
    newest = np.flatnonzero(snap.steps == snap.proxy_step)
    now = snap.attacked[newest[0]] if len(newest) else np.zeros(len(scenario.agents), bool)
    rows = []
    for a in scenario.agents[1:]:
        share = float(snap.attacked[seen, a.id].mean()) if seen.any() else float("nan")
        state = "attacked" if now[a.id] else "delivered"
        rows.append(f"| {a.id} | {modes.get(a.id, 'auto')} | {state} | {share:.2f} |")
    pace = (
        "not reported"
        if pace_hz is None
        else "as fast as lockstep"
        if pace_hz == 0
        else f"{pace_hz:g} steps/s"
    )
    lines = [
        f"**run** `{run_id}` · **scenario** {scenario.name} · **controller** "
        f"{describe(scenario.controller)}",
        f"**step** {k} / {scenario.run.steps} · **t** {t} · **clock** {clock}",
        f"**pace** {pace} · measured {snap.step_rate:.1f} steps/s",
        f"**Theorem 1** {verdict}",
        f"**attack rate** nominal {alpha:.2f} (d = {max_burst}) · effective {eff_s}"
        f" · measured {measured:.3f}",
        "| agent | mode | now | attacked share |",
        "|---|---|---|---|",
        *rows,
    ]
    if precision_horizon is not None and k >= precision_horizon:
        lines[3] += (
            f" · **precision lost from step {precision_horizon}** (float64 rounding of the "
            "absolute states, not the loop)"
        )
    lines = ["  \n".join(lines[:5]), "", *lines[5:]]  # hard line breaks in the header
    if snap.applied:
        lines += ["", "**applied commands** (newest last)"]
        lines += [f"- {command_sentence(msg)}" for _role, msg in snap.applied[-4:]]
    return "\n".join(lines)
