"""The batched engine (agents/batched.py) against the per-agent reference (agents/simulate.py).

Both read the same noise and attack streams, so every run must agree to rounding (1e-9) in
every compensation mode, attack scope and schedule, with zero and non-zero delays and offsets.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from testudo.agents.attack_streams import attack_chains
from testudo.agents.batched import Draws, fast_draws, reference_draws, simulate_batch
from testudo.agents.measures import consensus_error, offsets_of
from testudo.agents.noise import attack_rng, link_rng, noise_rng
from testudo.agents.simulate import run_once
from testudo.model.scenario import parse_scenario

# The paper's A and B with gains for which A_x is Schur on this topology (rho ~ 0.97).
PAPER_DYNAMICS = """
[dynamics]
A = [[1.2, 0.25], [-0.2, 1.0]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
input_delay = {h1}
output_delay = {h2}
Q = [[1e-3, 0.0], [0.0, 1e-3]]
R = [[2e-3]]

[leader]
x0 = [1.0, 0.5]
input = [0.1]
"""
PAPER_GAINS = (
    [[0.97, 1.36]],
    [[0.97, 1.36]],
    [[0.9, 1.3]],
    [[0.97, 1.36]],
    [[1.0, 1.4]],
    [[0.97, 1.36]],
)
TOPOLOGY = """
[topology]
edges = [[0, 1], [0, 4], [1, 2], [2, 3], [4, 5], [5, 6], [2, 1, 0.5], [5, 4]]
"""

# A double integrator (position, velocity): offsets [p, 0] are feasible, (A - I) f = 0.
INTEGRATOR_DYNAMICS = """
[dynamics]
A = [[1.0, 0.1], [0.0, 1.0]]
B = [[0.005], [0.1]]
C = [[1.0, 0.0]]
input_delay = {h1}
output_delay = {h2}
Q = [[1e-5, 0.0], [0.0, 1e-4]]
R = [[1e-3]]

[leader]
x0 = [0.0, 1.0]
input = [0.0]
"""


def make_scenario(
    *,
    dynamics: str = PAPER_DYNAMICS,
    h1: int = 2,
    h2: int = 1,
    steps: int = 60,
    attack: str = "",
    compensation: str = "predict",
    offsets: bool = False,
    seed: int = 3,
):
    followers = []
    for i, gain in enumerate(PAPER_GAINS, start=1):
        if dynamics is INTEGRATOR_DYNAMICS:
            gain = [[3.0 + 0.2 * i, 4.0]]
        off = f"offset = [{-0.5 * i}, 0.0]\n" if offsets else ""
        followers.append(f"[[followers]]\nx0 = [{0.3 * i}, {-0.2 * i}]\ngain = {gain}\n{off}")
    text = (
        f"[run]\nsteps = {steps}\nseed = {seed}\n"
        + dynamics.format(h1=h1, h2=h2)
        + "\n".join(followers)
        + TOPOLOGY
        + attack
        + f'\n[protocol]\ncompensation = "{compensation}"\n'
    )
    return parse_scenario(text, "<test>")


BERNOULLI = "\n[attack]\nprobability = 0.6\nmax_burst = 2\n"
CASES = {
    "predict-attacked": dict(attack=BERNOULLI),
    "hold-attacked": dict(attack=BERNOULLI, compensation="hold"),
    "none-attacked": dict(attack=BERNOULLI, compensation="none"),
    "predict-no-attack": dict(),
    "hold-no-attack": dict(compensation="hold"),
    "link-scope-targets": dict(
        attack='\n[attack]\nprobability = 0.5\nmax_burst = 3\nscope = "link"\n'
        "targets = [1, 2, 5]\n",
        compensation="hold",
    ),
    # Windows from step 0: agent 2 never hears agent 1 at first (left out of (9)).
    "windows-periodic": dict(
        attack="\n[attack]\nprobability = 0.3\nmax_burst = 1\n"
        "[[attack.windows]]\nagents = [2, 3]\nstart = 0\nstop = 9\n"
        "[[attack.windows]]\nagents = [5]\nstart = 20\nstop = 31\n"
        "[[attack.periodic]]\nagents = [4]\nperiod = 10\nlength = 4\nphase = 3\n",
    ),
    "link-windows": dict(
        attack='\n[attack]\nprobability = 0.4\nmax_burst = 2\nscope = "link"\n'
        "[[attack.windows]]\nagents = [1]\nstart = 0\nstop = 12\n",
        compensation="none",
    ),
    "zero-delays": dict(h1=0, h2=0, attack=BERNOULLI),
    "input-delay-only": dict(h1=3, h2=0, attack=BERNOULLI, compensation="hold"),
    "output-delay-only": dict(h1=0, h2=2, attack=BERNOULLI),
    "offsets": dict(dynamics=INTEGRATOR_DYNAMICS, h1=1, h2=1, offsets=True, attack=BERNOULLI),
    "offsets-hold-zero-delay": dict(
        dynamics=INTEGRATOR_DYNAMICS,
        h1=0,
        h2=0,
        offsets=True,
        attack=BERNOULLI,
        compensation="hold",
    ),
}


def assert_same_runs(sc, runs, first_run=0):
    batch = simulate_batch(sc, runs, first_run=first_run, trajectories=True)
    offsets = offsets_of(sc)
    for a in range(runs):
        ref = run_once(sc, run=first_run + a)
        for field in ("x", "z", "x_hat", "u"):
            np.testing.assert_allclose(
                getattr(batch, field)[a], getattr(ref, field), rtol=1e-9, atol=1e-9, err_msg=field
            )
        np.testing.assert_array_equal(batch.attacked[a], ref.attacked)
        np.testing.assert_array_equal(batch.dropped[a], ref.dropped)
        np.testing.assert_allclose(
            batch.ms[a], consensus_error(ref.z, offsets), rtol=1e-9, atol=1e-12
        )
        assert batch.attack_share[a] == pytest.approx(ref.attacked[:, 1:].mean(), abs=1e-15)
    return batch


@pytest.mark.parametrize("case", sorted(CASES))
def test_batched_equals_reference(case):
    sc = make_scenario(**CASES[case])
    batch = assert_same_runs(sc, 2, first_run=5)
    if sc.attack.probability > 0 or sc.attack.windows:
        assert batch.attacked.any(), "the case must exercise the attack path"


def test_never_heard_sender_is_left_out():
    # Agent 2 is cut off for steps 0..8: with "none" its predictor has nothing for agent 1,
    # so (9) uses only the terms it has. The reference agrees, and u_2 differs from a run in
    # which agent 2 hears agent 1 from the start.
    cut = "\n[attack]\n[[attack.windows]]\nagents = [2]\nstart = 0\nstop = 9\n"
    sc = make_scenario(attack=cut, compensation="none", steps=15)
    batch = assert_same_runs(sc, 1)
    free = simulate_batch(make_scenario(compensation="none", steps=15), 1, trajectories=True)
    assert np.all(batch.u[0, :9, 2] == 0.1)  # no terms at all: u_0 only
    assert not np.allclose(free.u[0, :9, 2], 0.1)


def test_reference_draws_are_the_agents_streams():
    sc = make_scenario(attack=BERNOULLI, steps=20)
    d = reference_draws(sc, [4])
    g = noise_rng(sc.run.seed, 4, 3)
    for k in range(20):
        np.testing.assert_array_equal(d.normals[0, 3, k, :1], g.standard_normal(1))  # v(k)
        np.testing.assert_array_equal(d.normals[0, 3, k, 1:], g.standard_normal(2))  # w(k)
    np.testing.assert_array_equal(d.uniforms[0, 0], attack_rng(sc.run.seed, 4, 1).random(20))
    link = make_scenario(attack='\n[attack]\nprobability = 0.5\nscope = "link"\n', steps=20)
    chains = attack_chains(link)
    assert chains[:3] == ((0, 1), (2, 1), (1, 2))  # by receiver, then sender
    d = reference_draws(link, [0])
    np.testing.assert_array_equal(d.uniforms[0, 1], link_rng(link.run.seed, 0, 2, 1).random(20))


def test_explicit_draws_drive_the_engine():
    sc = make_scenario(attack=BERNOULLI, steps=30)
    ref = reference_draws(sc, range(3))
    a = simulate_batch(sc, 3, draws=ref)
    b = simulate_batch(sc, 3)  # the default: the same reference streams
    np.testing.assert_array_equal(a.ms, b.ms)
    # All-zero noise and uniforms of 1 (never below alpha): a noiseless, unattacked loop.
    quiet = Draws(np.zeros_like(ref.normals), np.ones_like(ref.uniforms))
    q = simulate_batch(sc, 3, draws=quiet, trajectories=True)
    assert not q.attacked.any()
    np.testing.assert_array_equal(q.x[0], q.x[2])
    with pytest.raises(ValueError, match=r"draws: expected normals \(2, 7, 30, 3\)"):
        simulate_batch(sc, 2, draws=ref)
    with pytest.raises(ValueError, match="is not 'reference', 'fast'"):
        simulate_batch(sc, 2, draws="slow")


def test_fast_draws_are_seeded_and_differ_from_reference():
    sc = make_scenario(attack=BERNOULLI, steps=40)
    a = simulate_batch(sc, 4, draws="fast")
    b = simulate_batch(sc, 4, draws="fast")
    np.testing.assert_array_equal(a.ms, b.ms)
    assert not np.allclose(a.ms, simulate_batch(sc, 4).ms)
    d = fast_draws(sc, range(4))
    assert d.normals.shape == (4, 7, 40, 3) and d.uniforms.shape == (4, 6, 40)


def test_chunks_do_not_change_results(monkeypatch):
    import testudo.agents.batched as batched

    sc = make_scenario(attack=BERNOULLI, steps=25)
    whole = simulate_batch(sc, 5, trajectories=True)
    monkeypatch.setattr(batched, "_CHUNK_BYTES", 1)  # one run per chunk
    seen = []
    parts = simulate_batch(sc, 5, trajectories=True, on_progress=lambda d, t: seen.append((d, t)))
    np.testing.assert_array_equal(whole.ms, parts.ms)
    np.testing.assert_array_equal(whole.u, parts.u)
    assert seen[-1] == (5 * 25 * 7, 5 * 25 * 7)
    assert all(b[0] > a[0] for a, b in itertools.pairwise(seen))


def test_one_seed_gives_identical_results_twice():
    sc = make_scenario(attack=BERNOULLI, steps=50, seed=11)
    a, b = simulate_batch(sc, 20), simulate_batch(sc, 20)
    np.testing.assert_array_equal(a.ms, b.ms)
    np.testing.assert_array_equal(a.dropped, b.dropped)
    other = simulate_batch(make_scenario(attack=BERNOULLI, steps=50, seed=12), 20)
    assert not np.array_equal(a.ms, other.ms)
