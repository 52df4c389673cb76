"""Seeded randomness: one generator per (seed, run, agent), shared by every driver.

Each agent draws, at every step k, first l standard normals for v(k) and then n for w(k).
The simulator, the batched engine and the agent processes all use these streams, which is
what lets a run over Zenoh reproduce the in-process run to the last bit.
"""

from __future__ import annotations

import numpy as np

# Spawn-key tags keep the noise and attack streams of one seed independent of each other.
_NOISE, _ATTACK, _LINK, _RESTART = 0, 1, 2, 3


def noise_rng(seed: int, run: int, agent: int) -> np.random.Generator:
    """The generator of agent `agent`'s w and v in Monte Carlo run `run`."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_NOISE, run, agent)))


def attack_rng(seed: int, run: int, receiver: int) -> np.random.Generator:
    """The generator of the Bernoulli attack draws against `receiver`."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_ATTACK, run, receiver)))


def link_rng(seed: int, run: int, sender: int, receiver: int) -> np.random.Generator:
    """The generator of the Bernoulli attack draws on the directed link sender -> receiver."""
    return np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(_LINK, run, sender, receiver))
    )


def restart_rng(seed: int, agent: int, step: int) -> np.random.Generator:
    """A fresh stream for an agent restarted at `step` (its old stream's state is lost)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_RESTART, agent, step)))


def sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """F with F F^T = cov, valid for semidefinite cov (Cholesky is not)."""
    vals, vecs = np.linalg.eigh(cov)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))
