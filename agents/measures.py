"""How far the formation is from consensus, the one definition every tool uses.

Definition 1 of the paper asks lim E||z_i(k) - z_0(k)||^2 = 0; with formation offsets f_i the
error of follower i is e_i(k) = ||z_i(k) - z_0(k) - f_i||^2 on the delay-free states (3)
(:func:`formation_errors` and :func:`consensus_error`, defined in testudo.model.formation for
every layer, re-exported here). With persistent noise it settles at a positive floor, not at
zero: :func:`noise_floor` measures it.
"""

from __future__ import annotations

import itertools

import numpy as np

from testudo.model.formation import consensus_error as consensus_error
from testudo.model.formation import formation_errors as formation_errors
from testudo.model.scenario import Scenario

DIVERGENCE_FACTOR = 1e6  # the end this many times above the start: diverged
GROWTH_TOLERANCE = 1e-3  # a fitted per-step factor above 1 + this, sustained: growth
GROWTH_WINDOW_GAIN = 10.0  # ... and growing at least this much across the fit window
MIN_WINDOW = 8  # fewer finite steps than this: no fit


def offsets_of(scenario: Scenario) -> np.ndarray:
    """[agent, n] formation offsets f_i, row 0 (the leader) zero."""
    return np.array([a.offset for a in scenario.agents])


def finite_or_none(v: float) -> float | None:
    """A float for strict JSON: None stands for NaN and infinity."""
    return float(v) if np.isfinite(v) else None


def noise_floor(ms: np.ndarray) -> float:
    """The level a mean-square error series settles at: its mean over the last quarter."""
    tail = ms[-max(1, len(ms) // 4) :]
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.mean(tail))


def growth_factor(ms: np.ndarray) -> float:
    """Per-step factor of a mean-square series: exp of the least-squares slope of log(ms).

    inf when a value is not finite, nan for fewer than MIN_WINDOW steps or a zero value.
    """
    ms = np.asarray(ms, dtype=float)
    if not bool(np.all(np.isfinite(ms))):
        return float("inf")
    if ms.size < MIN_WINDOW or not bool(np.all(ms > 0)):
        return float("nan")
    k = np.arange(ms.size, dtype=float)
    slope = np.polyfit(k - k.mean(), np.log(ms), 1)[0]
    return float(np.exp(slope))


def growing(ms: np.ndarray) -> bool:
    """The series grows as a trend: infinite, or a fitted factor above 1 + GROWTH_TOLERANCE
    that compounds to GROWTH_WINDOW_GAIN or more over the series."""
    g = growth_factor(ms)
    if not np.isfinite(g):
        return bool(np.isinf(g))
    return g > 1 + GROWTH_TOLERANCE and g ** (len(ms) - 1) >= GROWTH_WINDOW_GAIN


def diverged(ms: np.ndarray, *, valid: int | None = None) -> bool:
    """Divergence of the loop, by the growth rate of the error.

    Over the first `valid` steps (all when None: the precision horizon of an absolute-frame
    run, see agents/precision.py; what lies past it measures rounding, not the loop): the
    error is not finite, or its log grows as a trend over the second half of the steps
    (:func:`growing`), or the last step is DIVERGENCE_FACTOR times the first.
    """
    ms = np.asarray(ms, dtype=float)[: len(ms) if valid is None else max(valid, 1)]
    if not bool(np.all(np.isfinite(ms))):
        return True
    if ms[-1] > DIVERGENCE_FACTOR * max(ms[0], 1e-12):
        return True
    return growing(ms[len(ms) // 2 :])


def judge(ms: np.ndarray, horizon: int | None, frame: str) -> dict:
    """The verdict on a mean-square error series: divergence by its growth rate, and where
    an absolute-frame result loses its digits (steps at and after the horizon)."""
    T = len(ms)
    lost = horizon if frame == "absolute" and horizon is not None and horizon < T else None
    valid = T if lost is None else max(lost, 1)
    body = ms[:valid]
    with np.errstate(over="ignore", invalid="ignore"):
        growth = growth_factor(body[len(body) // 2 :])
    return {
        "precision_horizon": horizon,
        "precision_lost_from": lost,
        "valid_steps": valid,
        "diverged": diverged(ms, valid=valid),
        "growth_per_step": growth if np.isfinite(growth) else None,
    }


def growth_cause(ms: np.ndarray, horizon: int | None, rho_A: float) -> dict:
    """Why an absolute-frame error grows, told by the growth rate: "loop" (it grows before the
    precision horizon), "precision" (it grows only past the horizon, at rho(A)^2 per step: the
    rounding of |x| squared), "unclear" (past the horizon, at another rate) or None.

    Returns {cause, growth_before, growth_after, digits_rate, text}.
    """
    v = judge(ms, horizon, "absolute")
    lost, digits = v["precision_lost_from"], float(rho_A) ** 2
    after = float("nan")
    if lost is not None:
        tail = np.asarray(ms[lost:], dtype=float)
        tail = tail[len(tail) // 2 :]  # past the transition from the floor to the rounding
        finite = tail[np.isfinite(tail)]
        after = growth_factor(finite) if finite.size else float("inf")
    before = v["growth_per_step"]
    if v["diverged"]:
        cause = "loop"
        rate = "" if before is None else f" x{before:.4g} per step"
        text = f"the loop diverges: the error grows{rate} within the precision horizon"
    elif lost is not None and np.isfinite(after) and growing(finite):
        if abs(after / digits - 1) < 0.1:
            cause = "precision"
            text = (
                f"precision lost from step {lost}: past it the error grows x{after:.4g} per step, "
                f"rho(A)^2 = {digits:.4g}: the rounding of the absolute states, not the loop"
            )
        else:
            cause = "unclear"
            text = (
                f"past the precision horizon (step {lost}) the error grows x{after:.4g} per step, "
                f"not rho(A)^2 = {digits:.4g}: rerun with `testudo simulate --frame leader`"
            )
    elif lost is not None:
        cause, text = None, f"precision lost from step {lost} (absolute coordinates)"
    else:
        cause, text = None, None
    return {
        "cause": cause,
        "growth_before": before,
        "growth_after": after if np.isfinite(after) else None,
        "digits_rate": digits,
        "text": text,
    }


def windows(T: int) -> list[tuple[int, int]]:
    """Step windows [lo, hi) of the report tables: 0, T/10, T/4, T/2, 3T/4, T."""
    edges = sorted({0, T // 10, T // 4, T // 2, 3 * T // 4, T})
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]
