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

from testudo.agents.batched import Frame, reference_draws, simulate_batch
from testudo.agents.dos import effective_attack_rate
from testudo.agents.measures import judge, noise_floor
from testudo.agents.precision import precision_horizon
from testudo.scenario import NO_ATTACK, Scenario


def sweep_grid(
    sc: Scenario,
    alphas: list[float],
    bursts: list[int],
    modes: list[str],
    runs: int,
    *,
    on_cell: Callable[[], None] | None = None,
    frame: Frame = "absolute",
) -> dict:
    """Noise floor and divergence over (mode, alpha, d), every cell on the same draws.

    Common random numbers: one set of reference draws serves every cell, so differences
    between cells come from the attack settings, not from sampling noise. In the absolute
    frame a cell's verdict and floor use only the steps before its precision horizon
    (agents/precision.py); the leader frame has none.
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
        "frame": frame,
        "alpha": alphas,
        "max_burst": bursts,
        "attack_rate_effective": [[effective_attack_rate(a, d) for d in bursts] for a in alphas],
        "modes": {},
    }
    for mode in modes:
        floor = np.empty((len(alphas), len(bursts)))
        grew = np.zeros_like(floor, dtype=bool)
        lost = np.full(floor.shape, None, dtype=object)
        for (i, a), (j, d) in itertools.product(enumerate(alphas), enumerate(bursts)):
            cell = dataclasses.replace(
                sc,
                attack=dataclasses.replace(base, probability=a, max_burst=d),
                compensation=mode,
            )
            with np.errstate(over="ignore", invalid="ignore"):
                ms = simulate_batch(cell, runs, draws=draws, frame=frame).ms.mean(axis=0)
            horizon = horizon_of(cell) if frame == "absolute" else None
            v = judge(ms, horizon, frame)
            floor[i, j] = noise_floor(ms[: v["valid_steps"]])
            grew[i, j], lost[i, j] = v["diverged"], v["precision_lost_from"]
            if on_cell is not None:
                on_cell()
        out["modes"][mode] = {
            "noise_floor": [[_finite(v) for v in row] for row in floor],
            "diverged": grew.tolist(),
            "precision_lost_from": lost.tolist(),
        }
    return out


def horizon_of(sc: Scenario) -> int | None:
    """The precision horizon K of a cell, or None when it lies past the cell's steps (cheap:
    the floor is only measured when the 2 tr(Q) lower bound would put K inside the run)."""
    bound = precision_horizon(sc, floor=2 * float(np.trace(sc.dynamics.Q))).step
    if bound is None or bound >= sc.run.steps:
        return None
    return precision_horizon(sc).step


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None
