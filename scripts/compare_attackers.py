"""InnovationJammer against the Bernoulli DoS at the same long-run loss rate (docs/attackers.md).

    .venv/bin/python scripts/compare_attackers.py [RUNS] [THRESHOLD]

formation-wedge under wedge-attacker-jammer's InnovationJammer at THRESHOLD (bursts <= 3), then
under the built-in Bernoulli DoS with alpha chosen so that its effective rate (alpha capped at
d = 3, testudo.agents.dos.effective_attack_rate) equals the jammer's measured rate. Each run's
floor is the mean of the last quarter of its mean-square formation error; both attacks see the
same noise draws per run (common random numbers), so the paired difference is the sharper test.
"""

from __future__ import annotations

import sys

import numpy as np

import testudo
from testudo.agents.dos import effective_attack_rate

D = 3  # formation-wedge's burst bound, and the jammer's
Z95 = 1.96


def per_run_floor(ms: np.ndarray) -> np.ndarray:
    """[run] the mean of the last quarter of each run's error."""
    return ms[:, 3 * ms.shape[1] // 4 :].mean(axis=1)


def alpha_for(rate: float) -> float:
    """The Bernoulli alpha whose effective rate under d = D is `rate` (bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if effective_attack_rate(mid, D) < rate else (lo, mid)
    return (lo + hi) / 2


def ci(x: np.ndarray) -> str:
    return f"{x.mean():.5f} +- {Z95 * x.std(ddof=1) / np.sqrt(len(x)):.5f}"


def main(runs: int, threshold: float) -> None:
    jammer = {"name": "jammer", "attacker": "attackers.py:InnovationJammer", "sees": "packets",
              "params": {"threshold": threshold}}  # fmt: skip
    jam = testudo.load_scenario("wedge-attacker-jammer").replace(attack={"plugin": [jammer]})
    j = testudo.simulate(jam, runs=runs)
    alpha = alpha_for(float(j.attack_share.mean()))
    wedge = testudo.load_scenario("formation-wedge").replace(
        attack={"probability": alpha, "max_burst": D}
    )
    b = testudo.simulate(wedge, runs=runs, engine="reference")
    fj, fb = per_run_floor(j.ms), per_run_floor(b.ms)
    print(f"threshold {threshold}, {runs} runs of {jam.run.steps} steps; Bernoulli alpha "
          f"{alpha:.4f}")  # fmt: skip
    for name, s, f in (("InnovationJammer", j, fj), ("Bernoulli", b, fb)):
        print(f"{name}: attacked share {ci(s.attack_share)}, floor {ci(f)} (95 % CI)")
    print(f"paired difference jammer - Bernoulli: {ci(fj - fb)} (95 % CI)")


if __name__ == "__main__":
    main(
        int(sys.argv[1]) if len(sys.argv) > 1 else 60,
        float(sys.argv[2]) if len(sys.argv) > 2 else 0.15,
    )
