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


def diverged(ms: np.ndarray) -> bool:
    """Not finite, or the final error DIVERGENCE_FACTOR times the initial one."""
    if not bool(np.all(np.isfinite(ms))):
        return True
    return bool(ms[-1] > DIVERGENCE_FACTOR * max(ms[0], 1e-12))


def windows(T: int) -> list[tuple[int, int]]:
    """Step windows [lo, hi) of the report tables: 0, T/10, T/4, T/2, 3T/4, T."""
    edges = sorted({0, T // 10, T // 4, T // 2, 3 * T // 4, T})
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]
