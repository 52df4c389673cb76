"""N-follower scenarios for the scale figures: formation-wedge's plant on a tree, one gain.

Every follower i >= 1 hears exactly one agent, its parent (i - 1) // FANOUT (agent 0, the
leader, for the first FANOUT followers). With unit weights L + diag(b) is then unit lower
triangular in the agents' order, so all its eigenvalues are 1 whatever N is, and the
eigenvalues of A_x = I (x) A - (L + diag(b)) (x) B_bar G (Theorem 1) are those of
A - B_bar G alone. One gain, designed once on a small tree by agents/design.py, therefore
makes A_x Schur for every N: `testudo check` passes for each generated file.

The plant is scenarios/formation-wedge.toml's (planar double integrators, position measured,
one step of input and of output delay): unlike Example 1's (|eig(A)| = 1.118), its runs stay
bounded under the attack for thousands of steps, so long bench runs never overflow. The attack
is wedge's Bernoulli DoS, alpha = 0.3, d = 3, on every follower: the proxy drops packets in
the scale runs too.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from testudo.agents.design import design_common_gain
from testudo.agents.noise import Stream, stream
from testudo.model.scenario import parse_scenario

FANOUT = 4
ALPHA, MAX_BURST = 0.3, 3

_PLANT = """\
[dynamics]
A = [[1.0, 0.0, 0.1, 0.0], [0.0, 1.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
B = [[0.005, 0.0], [0.0, 0.005], [0.1, 0.0], [0.0, 0.1]]
C = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
input_delay = 1
output_delay = 1
Q = [[1e-5, 0.0, 0.0, 0.0], [0.0, 1e-5, 0.0, 0.0], [0.0, 0.0, 1e-4, 0.0], [0.0, 0.0, 0.0, 1e-4]]
R = [[1e-3, 0.0], [0.0, 1e-3]]

[leader]
x0 = [0.0, 0.0, 1.0, 0.2]
input = [0.0, 0.0]
"""


def parent(i: int) -> int:
    """The one in-neighbour of follower i (0 = the leader)."""
    return (i - 1) // FANOUT


def edges(n_followers: int) -> list[tuple[int, int]]:
    """The (sender, receiver) edges of the bench's fleet: each follower hears its parent.

    Args:
        n_followers: the followers.
    """
    return [(parent(i), i) for i in range(1, n_followers + 1)]


def fleet_toml(n_followers: int, *, gain: np.ndarray, steps: int = 200, seed: int = 1) -> str:
    """The TOML text of a fleet of `n_followers` followers with common gain `gain` (m x n)."""
    if n_followers < 1:
        raise ValueError(f"n_followers: {n_followers} < 1")
    rng = stream(Stream.FLEET, seed, n_followers)  # initial states around the leader's
    pos = rng.uniform(-5.0, 5.0, size=(n_followers, 2))
    x0 = np.hstack([pos, np.zeros((n_followers, 2))])  # at rest, around the leader's start
    g = ", ".join("[" + ", ".join(f"{v:.10g}" for v in row) + "]" for row in np.atleast_2d(gain))
    head = (
        f'name = "fleet-{n_followers}"\n'
        f"description = \"{n_followers} followers of Example 1's plant on a {FANOUT}-ary tree, "
        f'one designed gain (testudo.frontend.bench.fleet)"\n\n'
        f"[run]\nsteps = {steps}\ndt = 0.1\nseed = {seed}\n\n{_PLANT}"
    )
    body = [
        f"\n[[followers]]\nx0 = [{', '.join(f'{v:.6f}' for v in row)}]\ngain = [{g}]\n"
        for row in x0.tolist()
    ]
    pairs = ", ".join(f"[{j}, {i}]" for j, i in edges(n_followers))
    tail = (
        f'\n[topology]\nfigure = "{FANOUT}-ary tree rooted at the leader"\nedges = [{pairs}]\n'
        f"\n[attack]\nprobability = {ALPHA}\nmax_burst = {MAX_BURST}\n"
    )
    return head + "".join(body) + tail


@functools.cache
def designed_gain() -> np.ndarray:
    """The common gain of agents/design.py for the tree (the same for every N, see above)."""
    probe = fleet_toml(FANOUT + 1, gain=np.zeros((2, 4)))
    res = design_common_gain(parse_scenario(probe, "<fleet probe>"))
    assert res.consensusable, res.reason
    return np.round(np.asarray(res.gains[0]), 6)  # readable; the tests re-check Theorem 1


def write_fleet(n_followers: int, path: str | Path, *, steps: int = 200, seed: int = 1) -> Path:
    """Write the fleet scenario of `n_followers` followers to `path`."""
    path = Path(path)
    path.write_text(fleet_toml(n_followers, gain=designed_gain(), steps=steps, seed=seed))
    return path


if __name__ == "__main__":  # python -m testudo.frontend.bench.fleet N OUT.toml [STEPS]
    import sys

    if len(sys.argv) not in (3, 4):
        sys.exit("usage: python -m testudo.frontend.bench.fleet N OUT.toml [STEPS]")
    steps = int(sys.argv[3]) if len(sys.argv) == 4 else 200
    print(write_fleet(int(sys.argv[1]), sys.argv[2], steps=steps))
