"""Theorem 1 quantities (being built)."""

from __future__ import annotations


def effective_attack_rate(alpha: float, d: int) -> float:
    """Stationary share of attacked steps of Bernoulli(alpha) with runs capped at d.

    The run length r = 0..d is a Markov chain with stationary weights alpha^r, so the rate is
    (alpha + ... + alpha^d) / (1 + alpha + ... + alpha^d).
    """
    powers = [alpha**r for r in range(d + 1)]
    return sum(powers[1:]) / sum(powers)
