"""Seeded randomness: every random stream of testudo, each with its own spawn-key tag.

A stream is ``SeedSequence(seed, spawn_key=(tag, *key))``: one seed gives independent streams
per tag and key. Each agent draws, at every step k, first l standard normals for v(k) and then
n for w(k) (stream NOISE, key (run, agent)). The simulator, the batched engine and the agent
processes all use these streams, which is what lets a run over Zenoh reproduce the in-process
run to the last bit. Every generator of testudo comes from :func:`stream`; the tags are
distinct (tests/test_streams.py lists them all).
"""

from __future__ import annotations

import enum

import numpy as np


class Stream(enum.IntEnum):
    """The spawn-key tag of each kind of random stream (its first key element)."""

    NOISE = 0  # (run, agent): v(k) then w(k) of one agent
    ATTACK = 1  # (run, receiver): the Bernoulli DoS chain of a receiver
    LINK = 2  # (run, sender, receiver): the Bernoulli DoS chain of a directed link
    RESTART = 3  # (agent, step): an agent restarted at a step (its old stream is lost)
    FAST = 4  # (first run, runs): the batched engine's one generator per chunk of runs
    GROWTH = 5  # (): the noise-free Monte Carlo of testudo.agents.theory.attacked_growth
    FLEET = 6  # (followers,): initial states of the bench's generated fleets
    MARKOV = 7  # (run, model, unit...): a Gilbert-Elliott chain (unit: receiver or link)
    BUDGET = 8  # (run, model, unit...): a budget DoS chain's "random" strategy draws
    DELAY = 9  # (run, model, sender, receiver): a delay model's draws on one edge
    INJECT = 10  # (run, model, sender, receiver): an injection's draws on one edge
    CONTROLLER = 11  # (run, agent): the seed a follower's controller gets (ControllerContext)
    THEORY = 12  # (closed form,): a closed form's own Monte Carlo, keyed by a TheoryKey
    LATENCY = 13  # (run, model, sender, receiver): a latency model's draws on one edge
    PLUGIN = 15  # (run, plug-in): a plug-in attacker's own generator (AttackerContext.rng)


class TheoryKey(enum.IntEnum):
    """The key of each closed form's own Monte Carlo under Stream.THEORY.

    The values are fixed: a new value changes that closed form's numbers.
    """

    AGE1_RATES = 14  # agents/detector_theory.age1_rates


def stream(tag: Stream, seed: int, *key: int) -> np.random.Generator:
    """The generator of stream `tag` with `key` under `seed`."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(tag), *key)))


def noise_rng(seed: int, run: int, agent: int) -> np.random.Generator:
    """The generator of agent `agent`'s w and v in Monte Carlo run `run`."""
    return stream(Stream.NOISE, seed, run, agent)


def attack_rng(seed: int, run: int, receiver: int) -> np.random.Generator:
    """The generator of the Bernoulli attack draws against `receiver`."""
    return stream(Stream.ATTACK, seed, run, receiver)


def link_rng(seed: int, run: int, sender: int, receiver: int) -> np.random.Generator:
    """The generator of the Bernoulli attack draws on the directed link sender -> receiver."""
    return stream(Stream.LINK, seed, run, sender, receiver)


def model_rng(
    tag: Stream, seed: int, run: int, model: int, unit: int | tuple
) -> np.random.Generator:
    """The generator of fault model `model` (its index within its kind) on one unit."""
    key = (unit,) if isinstance(unit, int) else tuple(unit)
    return stream(tag, seed, run, model, *key)


def controller_seed(seed: int, run: int, agent: int) -> int:
    """ControllerContext.seed of follower `agent`: a 63-bit integer from its own stream."""
    return int(stream(Stream.CONTROLLER, seed, run, agent).integers(1 << 63))


def restart_rng(seed: int, agent: int, step: int) -> np.random.Generator:
    """A fresh stream for an agent restarted at `step` (its old stream's state is lost)."""
    return stream(Stream.RESTART, seed, agent, step)


def sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """F with F F^T = cov, valid for semidefinite cov (Cholesky is not)."""
    vals, vecs = np.linalg.eigh(cov)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))
