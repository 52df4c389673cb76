"""The observer's honest error: Lyapunov/Riccati numbers against a Monte Carlo of the core."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents.core import AgentCore
from testudo.agents.estimation import estimation_gap
from testudo.model.messages import vector
from testudo.model.scenario import load_scenario


def _monte_carlo_mse(sc, runs: int, steps: int, tail: int) -> tuple[float, float]:
    """E||z(k) - x^(k|k)||^2 of the leader's filter over the last `tail` steps, and its SE."""
    per_run = []
    for r in range(runs):
        core = AgentCore(sc, 0, run=r)
        errs = []
        for k in range(steps):
            core.sense()
            rec = core.act()
            if k >= steps - tail:
                errs.append(float(np.sum((vector(rec.z) - vector(rec.x_hat)) ** 2)))
            core.advance()
        per_run.append(np.mean(errs))
    per_run = np.array(per_run)
    return float(per_run.mean()), float(per_run.std(ddof=1) / np.sqrt(runs))


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_actual_error_matches_monte_carlo_and_exceeds_what_the_filter_believes(
    scenario_dir, name
) -> None:
    sc = load_scenario(scenario_dir / f"{name}.toml").with_overrides(seed=11)
    gap = estimation_gap(sc.dynamics)
    mse, se = _monte_carlo_mse(sc, runs=150, steps=120, tail=60)
    assert abs(mse - gap.actual) < 4 * se + 0.02 * gap.actual, (mse, se, gap)
    # The coloured noise makes (6) overconfident: what it believes is measurably too small...
    assert gap.believed < mse - 4 * se
    # ...while no estimator can do much better, and none does better than optimal.
    assert gap.optimal <= gap.actual
    assert 0.0 <= gap.excess < 0.05


def test_without_output_delay_the_filter_is_the_optimal_one(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    import dataclasses

    dyn = dataclasses.replace(sc.dynamics, h2=0)
    gap = estimation_gap(dyn)
    assert gap.actual == pytest.approx(gap.believed, rel=1e-9)
    assert gap.optimal == pytest.approx(gap.believed, rel=1e-9)


def test_check_reports_the_gap(scenario_dir, capsys) -> None:
    import json

    from testudo.frontend.cli import main

    path = scenario_dir / "paper-example-2.toml"
    assert main(["check", str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["estimation"]
    want = estimation_gap(load_scenario(path).dynamics)
    assert got["mse_actual"] == pytest.approx(want.actual, rel=1e-12)
    assert got["mse_believed"] < got["mse_optimal"] <= got["mse_actual"]
