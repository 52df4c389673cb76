"""How far the formation is from consensus, the one definition every tool uses.

Definition 1 of the paper asks lim E||z_i(k) - z_0(k)||^2 = 0; with formation offsets f_i the
error of follower i is e_i(k) = ||z_i(k) - z_0(k) - f_i||^2 on the delay-free states (3). With
persistent noise it settles at a positive floor, not at zero: :func:`noise_floor` measures it.
"""

from __future__ import annotations

import itertools

import numpy as np

from testudo.scenario import Scenario

DIVERGENCE_FACTOR = 1e6  # the end this many times above the start: diverged
GROWTH_TOLERANCE = 1e-3  # a fitted per-step factor above 1 + this, sustained: growth
GROWTH_WINDOW_GAIN = 10.0  # ... and growing at least this much across the fit window
MIN_WINDOW = 8  # fewer finite steps than this: no fit


def offsets_of(scenario: Scenario) -> np.ndarray:
    """[agent, n] formation offsets f_i, row 0 (the leader) zero."""
    return np.array([a.offset for a in scenario.agents])


def formation_errors(z: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """e_i(k) = ||z_i(k) - z_0(k) - f_i||^2, [..., follower] from z [..., agent, n]."""
    with np.errstate(over="ignore", invalid="ignore"):
        err = z[..., 1:, :] - z[..., :1, :] - offsets[1:]
        return np.einsum("...i,...i->...", err, err)


def consensus_error(z: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Mean over followers of e_i(k), from z [..., agent, n] (Definition 1 with offsets)."""
    with np.errstate(over="ignore", invalid="ignore"):
        err = z[..., 1:, :] - z[..., :1, :] - offsets[1:]
        return np.einsum("...ai,...ai->...", err, err) / err.shape[-2]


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


def windows(T: int) -> list[tuple[int, int]]:
    """Step windows [lo, hi) of the report tables: 0, T/10, T/4, T/2, 3T/4, T."""
    edges = sorted({0, T // 10, T // 4, T // 2, 3 * T // 4, T})
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]
