"""Sweeps: the error floor over a grid of attack settings, per compensation mode.

Every cell runs the batched engine (testudo.agents.batched) on the same reference draws
(common random numbers), so differences between cells come from the attack settings, not
from sampling noise.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable

import numpy as np

from testudo.agents.batched import reference_draws, simulate_batch
from testudo.agents.dos import effective_attack_rate
from testudo.agents.measures import diverged, noise_floor
from testudo.scenario import NO_ATTACK, Scenario


def sweep_grid(
    sc: Scenario,
    alphas: list[float],
    bursts: list[int],
    modes: list[str],
    runs: int,
    *,
    on_cell: Callable[[], None] | None = None,
) -> dict:
    """Noise floor and divergence over (mode, alpha, d), every cell on the same draws.

    Common random numbers: one set of reference draws serves every cell, so differences
    between cells come from the attack settings, not from sampling noise.
    """
    base = sc.attack
    if base == NO_ATTACK:  # no [attack] section: let the Bernoulli attack reach everyone
        base = dataclasses.replace(base, targets=tuple(a.id for a in sc.agents[1:]))
    draws = reference_draws(sc, range(runs))
    out: dict = {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "alpha": alphas,
        "max_burst": bursts,
        "attack_rate_effective": [[effective_attack_rate(a, d) for d in bursts] for a in alphas],
        "modes": {},
    }
    for mode in modes:
        floor = np.empty((len(alphas), len(bursts)))
        grew = np.zeros_like(floor, dtype=bool)
        for (i, a), (j, d) in itertools.product(enumerate(alphas), enumerate(bursts)):
            cell = dataclasses.replace(
                sc,
                attack=dataclasses.replace(base, probability=a, max_burst=d),
                compensation=mode,
            )
            with np.errstate(over="ignore", invalid="ignore"):
                ms = simulate_batch(cell, runs, draws=draws).ms.mean(axis=0)
            floor[i, j], grew[i, j] = noise_floor(ms), diverged(ms)
            if on_cell is not None:
                on_cell()
        out["modes"][mode] = {
            "noise_floor": [[_finite(v) for v in row] for row in floor],
            "diverged": grew.tolist(),
        }
    return out


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None
