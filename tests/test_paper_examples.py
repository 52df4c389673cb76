"""The paper's examples as printed (Theorem 1 fails, the run diverges) and as designed.

The designed gains satisfy Theorem 1 and, without attacks, the mean-square consensus error
settles at a positive noise floor. Under the examples' own attacks it does not: Theorem 1's
conditions are not sufficient for these attack rates (a finding, recorded here as a test).
Runs are 200 steps: the leader is unstable (|eig A| = 1.118), its state reaches ~1e10 by then,
and much longer runs drown the consensus error in floating-point rounding.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.simulate import run_once
from testudo.agents.theory import check_theorem1
from testudo.model.scenario import NO_ATTACK, load_scenario

RUNS = 6


def _ms(sc) -> np.ndarray:
    """Mean over RUNS seeded runs and the followers of ||z_i - z_0 - f_i||^2, per step."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.mean(
            [consensus_error(run_once(sc, run=r).z, offsets_of(sc)) for r in range(RUNS)], axis=0
        )


def _quarters(ms: np.ndarray) -> tuple[float, float]:
    q = len(ms) // 4
    return float(ms[2 * q : 3 * q].mean()), float(ms[3 * q :].mean())


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_printed_example_fails_theorem_1_and_diverges(scenario_dir, name):
    sc = load_scenario(scenario_dir / f"{name}.toml")
    res = check_theorem1(sc)
    assert res.schur is False
    assert res.rho_closed_loop > 1.1
    assert res.rho_observer < 1  # the observer condition holds; the gains are the problem
    ms = _ms(sc)
    assert not np.all(np.isfinite(ms)) or ms[-1] > 1e6 * ms[0]


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_designed_example_settles_to_a_noise_floor_without_attacks(scenario_dir, name):
    sc = load_scenario(scenario_dir / f"{name}-designed.toml")
    res = check_theorem1(sc)
    assert res.schur, res.failures
    assert res.rho_closed_loop < 0.975
    ms = _ms(dataclasses.replace(sc, attack=NO_ATTACK))
    q3, q4 = _quarters(ms)
    assert ms[0] > 5.0  # the initial disagreement ...
    assert 0.05 < q4 < ms[0] / 3  # ... falls to a floor that is not zero
    assert 0.8 < q4 / q3 < 1.25  # and stays there between the third and last quarter


@pytest.mark.parametrize("name", ["paper-example-1", "paper-example-2"])
def test_designed_example_is_not_mean_square_stable_under_its_attacks(scenario_dir, name):
    """Theorem 1 holds, yet the attacked loop grows: its conditions are not sufficient here.

    The error keeps growing over the run; with the attack off the same seeds settle (above).
    """
    sc = load_scenario(scenario_dir / f"{name}-designed.toml")
    assert check_theorem1(sc).schur
    q3, q4 = _quarters(_ms(sc))
    floor = _quarters(_ms(dataclasses.replace(sc, attack=NO_ATTACK)))[1]
    assert q4 > 2 * q3
    assert q4 > 1e3 * floor
