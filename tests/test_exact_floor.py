"""The exact floor under attack (agents/exact_floor.py) against independent computations: the
leader-frame Monte Carlo of the batched engine (99 % intervals over at least 400 runs), the
attack-free Lyapunov floor of agents/precision.py, and the noise-free growth of
agents/robust_design.py."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from testudo.agents import exact_floor as exact_floor_module
from testudo.agents import sweep as sweep_module
from testudo.agents.batched import simulate_batch
from testudo.agents.exact_floor import (
    MAX_MODES,
    closure_system,
    closures,
    exact_floor,
    not_exact,
    transient,
)
from testudo.agents.measures import noise_floor
from testudo.agents.mjls import (
    ONE_THREAD_MNK,
    Moments,
    NoisyJumpSystem,
    Split,
    _product,
    mode_free,
    stationary,
)
from testudo.agents.precision import attack_free_floor, precision_horizon
from testudo.agents.robust_design import AttackedLoop, design_attack_aware, with_gains
from testudo.agents.sweep import sweep_grid
from testudo.agents.theory import steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.frontend.bench import FIGURES, Context
from testudo.frontend.bench import noise_floor as noise_floor_bench
from testudo.frontend.cli import main
from testudo.model.scenario import load_scenario, parse_scenario

Z99 = 2.576  # two-sided 99 % normal quantile
RUNS = 400


def monte_carlo(sc, *, burn: int, keep: int = 200, runs: int = RUNS) -> tuple[float, float]:
    """Mean over runs of each run's mean square after `burn` steps, and its 99 % half-width."""
    sc = sc.with_overrides(steps=burn + keep)
    per_run = simulate_batch(sc, runs, draws="fast", frame="leader").ms[:, burn:].mean(axis=1)
    return float(per_run.mean()), Z99 * float(per_run.std(ddof=1)) / np.sqrt(runs)


def attack_off(sc):
    return dataclasses.replace(sc, attack=dataclasses.replace(sc.attack, probability=0.0))


@pytest.mark.parametrize("name", ["paper-example-1-robust", "formation-wedge"])
def test_attack_off_equals_the_lyapunov_floor(scenario_dir, name):
    sc = attack_off(load_scenario(scenario_dir / f"{name}.toml"))
    res = exact_floor(sc, settle=False)
    assert res.method == "exact" and res.modes == 1
    assert res.floor == pytest.approx(attack_free_floor(sc), rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-example-1-robust", "formation-wedge"])
def test_shipped_floor_inside_the_monte_carlo_interval(scenario_dir, name):
    sc = load_scenario(scenario_dir / f"{name}.toml")
    res = exact_floor(sc)
    assert res.method == "exact" and res.floor is not None
    mean, half = monte_carlo(sc, burn=max(150, res.settle_step))
    assert abs(res.floor - mean) <= half, (res.floor, mean, half)
    assert res.floor == pytest.approx(np.mean(res.per_follower), rel=1e-12)
    # the noise-free growth of the design (perfect estimates) is one block of the whole map
    assert res.ms_growth == pytest.approx(AttackedLoop.of(sc).ms_growth(
        [np.array(a.gain) for a in sc.agents[1:]]), rel=1e-8)  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["predict", "hold"])
@pytest.mark.parametrize("scope", ["receiver", "link"])
def test_modes_and_scopes_inside_the_monte_carlo_interval(scenario_dir, mode, scope):
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml")
    sc = dataclasses.replace(
        sc, compensation=mode, attack=dataclasses.replace(sc.attack, scope=scope)
    )
    res = exact_floor(sc)
    mean, half = monte_carlo(sc, burn=max(150, res.settle_step))
    assert abs(res.floor - mean) <= half, (res.floor, mean, half)


def test_transient_follows_the_monte_carlo_step_by_step(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml").with_overrides(steps=100)
    exact = transient(sc, 100)
    ms = simulate_batch(sc, 2000, draws="fast", frame="leader").ms
    half = Z99 * ms.std(axis=0, ddof=1) / np.sqrt(len(ms))
    outside = np.abs(ms.mean(axis=0) - exact) > np.maximum(half, 1e-9 * exact)
    assert outside.sum() <= 4, np.flatnonzero(outside)  # ~1 expected at 99 %
    assert exact[0] == pytest.approx(ms[0, 0], rel=1e-12)  # deterministic x0


def test_no_floor_without_mean_square_stability(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-example-1-designed.toml")
    res = exact_floor(sc)
    assert res.floor is None and res.per_follower == () and res.method == "exact"
    assert res.ms_growth == pytest.approx(1.0516, abs=1e-4)  # docs/robust-design.md
    assert "not mean-square stable" in res.reason


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("paper-example-2-robust", "windows"),
        ("wedge-hostile-network", "the budget model, delays"),
        ("wedge-controller-paper", "the \\[protocol\\] controller PaperProtocol"),
    ],
)
def test_where_it_does_not_apply_the_floor_is_measured(scenario_dir, name, why, capsys):
    sc = load_scenario(scenario_dir / f"{name}.toml")
    res = exact_floor(sc)
    assert res.floor is None and res.method == "measured"
    with pytest.raises(ValueError, match=why):
        raise ValueError(not_exact(sc))
    assert main(["check", "--json", sc.path]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["floor_exact"] is None and out["floor_exact_per_follower"] is None
    assert out["floor_method"].startswith("monte carlo (leader frame, 16 runs x 300 steps")


def test_too_many_modes_falls_back(scenario_dir):
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml")
    sc = dataclasses.replace(sc, attack=dataclasses.replace(sc.attack, max_burst=10))
    res = exact_floor(sc)  # closure {1, 2, 3}: 11^3 = 1331 modes
    assert res.floor is None and res.method == "measured" and res.modes == 11**3 > MAX_MODES
    assert f"limit {MAX_MODES}" in res.reason


def test_check_json_and_precision_horizon_use_the_exact_floor(scenario_dir, capsys):
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml")
    res = exact_floor(sc)
    assert main(["check", "--json", sc.path]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["floor_method"] == "exact"
    assert out["floor_exact"] == pytest.approx(res.floor, rel=1e-12)
    assert out["floor_exact_per_follower"] == pytest.approx(list(res.per_follower), rel=1e-12)
    assert out["floor_exact_settle_step"] == res.settle_step
    assert out["precision"]["floor"] == pytest.approx(res.floor, rel=1e-12)
    assert precision_horizon(sc).floor_model == "exact"
    assert main(["check", sc.path]) == 0
    assert f"exact {res.floor:.6g}" in capsys.readouterr().out


@pytest.mark.slow
def test_sweep_exact_agrees_with_batched_on_a_5x5_grid(scenario_dir, monkeypatch):
    """Every cell of `sweep --engine exact` inside the 99 % interval of the batched sweep's
    own runs (their spread taken from the very runs the sweep made)."""
    sc = load_scenario(scenario_dir / "paper-example-1-robust.toml").with_overrides(steps=400)
    alphas, bursts = [0.0, 0.15, 0.3, 0.45, 0.6], [0, 1, 2, 3, 4]
    seen = []

    def recording(*args, **kwargs):
        res = simulate_batch(*args, **kwargs)
        seen.append(res.ms)
        return res

    monkeypatch.setattr(sweep_module, "simulate_batch", recording)
    exact = sweep_grid(sc, alphas, bursts, ["predict"], 1, engine="exact")["modes"]["predict"]
    mc = sweep_grid(sc, alphas, bursts, ["predict"], RUNS, frame="leader")["modes"]["predict"]
    assert len(seen) == 25 and all(ms.shape == (RUNS, 400) for ms in seen)
    for (i, j), ms in zip(itertools.product(range(5), range(5)), seen, strict=True):
        if exact["noise_floor"][i][j] is None:
            assert mc["diverged"][i][j], (alphas[i], bursts[j])
            continue
        assert noise_floor(ms.mean(axis=0)) == pytest.approx(mc["noise_floor"][i][j])
        tail = ms[:, -100:].mean(axis=1)  # noise_floor's last quarter, run by run
        half = Z99 * tail.std(ddof=1) / np.sqrt(RUNS)
        assert abs(exact["noise_floor"][i][j] - mc["noise_floor"][i][j]) <= half, (i, j)


@st.composite
def applicable_scenarios(draw):
    """Small scalar loops under stationary Markov attacks: 2 or 3 followers, delays, every
    covered compensation mode and scope, sometimes a Gilbert-Elliott chain on top."""
    a = draw(st.sampled_from([0.9, 0.97, 1.0, 1.05, 1.1]))
    h1, h2 = draw(st.integers(0, 2)), draw(st.integers(0, 2))
    q, r = draw(st.sampled_from([1e-3, 1e-2])), draw(st.sampled_from([1e-3, 1e-2, 5e-2]))
    n_f = draw(st.integers(2, 3))
    edges = [[0, 1], [1, 2]] + ([[2, 1]] if draw(st.booleans()) else [])
    edges += [[0, 2]] if draw(st.booleans()) else []
    edges += [[draw(st.integers(1, 2)), 3]] if n_f == 3 else []
    gains = [draw(st.sampled_from([0.2, 0.35, 0.5, 0.65])) for _ in range(n_f)]
    followers = "".join(
        f"[[followers]]\nx0 = [{0.5 * (i + 1)}]\ngain = [[{g}]]\n\n" for i, g in enumerate(gains)
    )
    seed, mode = draw(st.integers(0, 1000)), draw(st.sampled_from(["predict", "hold", "none"]))
    alpha, d = draw(st.sampled_from([0.2, 0.4, 0.6])), draw(st.integers(1, 3))
    scope = draw(st.sampled_from(["receiver", "link"]))
    markov = ""
    if draw(st.booleans()):
        markov = "[[attack.markov]]\nname = 'ge'\nmean_loss = 0.1\nmean_burst = 2.0\n"
    text = f"""
name = "generated"
[run]
steps = 100
seed = {seed}
[dynamics]
A = [[{a}]]
B = [[1.0]]
C = [[1.0]]
input_delay = {h1}
output_delay = {h2}
Q = [[{q}]]
R = [[{r}]]
P0 = [[{q}]]
[leader]
x0 = [1.0]
input = [0.1]
{followers}
[topology]
edges = {edges}
[protocol]
compensation = "{mode}"
[attack]
probability = {alpha}
max_burst = {d}
scope = "{scope}"
{markov}"""
    return parse_scenario(text, "generated.toml")


@pytest.mark.slow
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])  # fmt: skip
@given(applicable_scenarios())
def test_generated_floor_inside_the_monte_carlo_interval(sc):
    res = exact_floor(sc)
    if res.method != "exact":  # every generated attack is a stationary chain: only size
        assert "too large for the exact method" in res.reason and res.modes > MAX_MODES
    assume(res.method == "exact")
    assume(res.floor is not None and res.ms_growth < 0.95)  # a Monte Carlo that settles
    mean, half = monte_carlo(sc, burn=max(100, res.settle_step), keep=300)
    assert abs(res.floor - mean) <= half, (res.floor, mean, half, sc.text)


SMALL = """
name = "small"
[run]
steps = 200
seed = 3
[dynamics]
A = [[1.05]]
B = [[1.0]]
C = [[1.0]]
input_delay = 1
output_delay = 1
Q = [[0.01]]
R = [[0.01]]
P0 = [[0.01]]
[leader]
x0 = [1.0]
input = [0.1]
[[followers]]
x0 = [0.5]
gain = [[0.5]]
[[followers]]
x0 = [1.5]
gain = [[0.5]]
[topology]
edges = [[0, 1], [1, 2], [2, 1]]
[attack]
probability = 0.4
max_burst = 2
"""


@pytest.mark.slow
def test_design_minimises_the_exact_floor(tmp_path, capsys):
    sc = parse_scenario(SMALL, str(tmp_path / "small.toml"))
    floor = design_attack_aware(sc, objective="floor", restarts=0, maxiter=40)
    growth = design_attack_aware(sc, restarts=0, maxiter=40)
    assert floor.objective == "floor" and growth.floor is None
    assert floor.floor == pytest.approx(exact_floor(with_gains(sc, floor.gains)).floor, rel=1e-9)
    assert floor.floor < floor.start_floor
    assert floor.floor < exact_floor(with_gains(sc, growth.gains)).floor  # each wins its own
    assert floor.ms_growth >= growth.ms_growth
    with pytest.raises(ValueError, match="objective: 'noise' is not 'growth' or 'floor'"):
        design_attack_aware(sc, objective="noise")


@pytest.mark.slow
def test_bench_pair_floor_exact_s_beside_floor_mc_s(tmp_path):
    ctx = Context(quick=True, scenario=tmp_path / "unused.toml")
    exact, mc = noise_floor_bench.floor_exact_s(ctx), noise_floor_bench.floor_mc_s(ctx)
    m = ctx.cache["noise_floor"]
    assert exact.value == m["exact_s"] > 0 and mc.value == m["mc_s"] > 0
    assert exact.baseline == mc.value and exact.ratio == pytest.approx(exact.value / mc.value)
    assert m["exact"] == pytest.approx(7.530985544, rel=1e-8) and m["modes"] == 27
    assert m["mc"] == pytest.approx(m["exact"], rel=0.1)  # 16 x 300: a few % of noise
    assert "floor_exact_s" in FIGURES and "floor_mc_s" in FIGURES


def test_link_bernoulli_with_a_receiver_chain_runs_batched():
    """Shrunk from the generator: link-scope Bernoulli chains and a receiver-scope
    Gilbert-Elliott chain broke AttackProcess.step over several runs (the receivers' hits
    were one [follower] row, not [run, follower])."""
    text = SMALL.replace("max_burst = 2", 'max_burst = 2\nscope = "link"\n[[attack.markov]]\n'
                         "name = 'ge'\nmean_loss = 0.1\nmean_burst = 2.0")  # fmt: skip
    sc = parse_scenario(text, "link-and-markov.toml")
    res = simulate_batch(sc, 3, draws="fast", frame="leader")
    assert res.ms.shape == (3, 200) and (res.attack_share > 0).all()
    assert exact_floor(sc, settle=False).modes == 3**3 * 2**2  # three links, two receivers


def dense_stationary(sys) -> np.ndarray:
    """sum_theta S_theta by one dense linear solve of Prop. 3.35 (Costa et al.): the first
    moments (I - L1) q = pi c, then (I - L2) vec S = vec N, L1 and L2 written out in full."""
    modes, s = sys.M.shape[:2]
    P = np.ones((1, 1))
    for Pk in sys.P:
        P = np.kron(P, Pk)
    pi = sys.stationary_modes()
    L1 = np.einsum("st,tij->tisj", P, sys.M).reshape(modes * s, modes * s)
    q = np.linalg.solve(np.eye(modes * s) - L1, (pi[:, None] * sys.c).ravel()).reshape(modes, s)
    Mt = np.einsum("tij,st,sj->ti", sys.M, P, q)
    N = pi[:, None, None] * (sys.c[:, :, None] * sys.c[:, None, :] + sys.W)
    N += Mt[:, :, None] * sys.c[:, None, :] + sys.c[:, :, None] * Mt[:, None, :]
    L2 = np.einsum("st,tia,tjb->tijsab", P, sys.M, sys.M).reshape(modes * s * s, -1)
    S = np.linalg.solve(np.eye(len(L2)) - L2, N.ravel()).reshape(modes, s, s)
    return S.sum(axis=0)


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_stationary_by_blocks_equals_one_dense_solve(mode):
    """The mode-free split (filters' errors by one Lyapunov equation, the rest iterated) against
    the whole coupled system solved at once; "none" with a stable A has first moments."""
    text = SMALL.replace("A = [[1.05]]", "A = [[0.95]]") + f'[protocol]\ncompensation = "{mode}"\n'
    sc = parse_scenario(text, "small.toml")
    dyn = sc.dynamics
    K, _ = steady_state_kalman(np.array(dyn.A), DelayFreeTransform(dyn).C_bar,
                               np.array(dyn.Q), np.array(dyn.R))  # fmt: skip
    sys = closure_system(sc, closures(sc)[0], K)
    a, b = mode_free(sys)
    assert a.size >= 2 * len(sc.agents) and b.size and len(sys.M) == 9
    assert np.any(sys.c) == (mode == "none")
    assert sys.growth() < 1
    S, ref = stationary(sys), dense_stationary(sys)
    assert np.abs(S - ref).max() <= 1e-9 * np.abs(ref).max()


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_transient_by_blocks_equals_the_full_moments(scenario_dir, mode, monkeypatch):
    """The transient with the filters' errors as one moment (mjls.Moments) against the per-mode
    moments of every state (NoisyJumpSystem.step), from x0 and P0 through the early steps."""
    robust = load_scenario(scenario_dir / "paper-example-1-robust.toml")
    small = parse_scenario(SMALL.replace("A = [[1.05]]", "A = [[0.95]]"), "small.toml")
    for sc in (dataclasses.replace(robust, compensation=mode),
               dataclasses.replace(small, compensation=mode)):  # fmt: skip
        by_blocks = transient(sc, 40)
        with monkeypatch.context() as m:
            m.setattr(
                exact_floor_module, "mode_free", lambda sys: (np.arange(0), np.arange(sys.size))
            )
            full = transient(sc, 40)
        assert np.all(np.isfinite(full)) and full[-1] > 0
        assert np.abs(by_blocks - full).max() <= 1e-12 * np.abs(full).max(), mode


def random_system(seed: int, na: int = 4, nb: int = 3) -> NoisyJumpSystem:
    """A random mean-square stable MJLS whose first na states see no mode, every term set
    (c and the noise differ by mode on the rest), two chains of 3 and 2 states."""
    rng = np.random.default_rng(seed)
    P = tuple(rng.dirichlet(np.ones(k), size=k) for k in (3, 2))
    modes, s = 6, na + nb
    M = np.zeros((modes, s, s))
    F = rng.standard_normal((na, na))
    M[:, :na, :na] = 0.6 * F / np.abs(np.linalg.eigvals(F)).max()
    M[:, na:, :na] = rng.standard_normal((modes, nb, na))
    M[:, na:, na:] = 0.25 * rng.standard_normal((modes, nb, nb))
    c = np.concatenate([np.broadcast_to(rng.standard_normal(na), (modes, na)),
                        rng.standard_normal((modes, nb))], axis=1)  # fmt: skip
    G = rng.standard_normal((modes, s, 3))
    G[:, :na] = G[0, :na]
    return NoisyJumpSystem(M, c, G @ np.transpose(G, (0, 2, 1)), P, {})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_blocks_on_a_random_system_with_every_term(seed):
    """Stationary and step by step, the split against the whole system: the dense solve of
    Prop. 3.35 and NoisyJumpSystem.step (here c and W differ by mode on the rest, unlike the
    attacked loop, where c_b = 0)."""
    sys = random_system(seed)
    a, b = mode_free(sys)
    assert a.tolist() == [0, 1, 2, 3] and sys.growth() < 1
    S, ref = stationary(sys), dense_stationary(sys)
    assert np.abs(S - ref).max() <= 1e-9 * np.abs(ref).max()
    x0, first = np.random.default_rng(seed).standard_normal(sys.size), np.eye(1, 6)[0]
    mom, split = Moments.start(x0, first, a, b), Split.of(sys, a, b)
    Sf, qf, pi = np.outer(x0, x0)[None] * first[:, None, None], x0 * first[:, None], first
    for _ in range(100):
        mom, pi = mom.step(split), sys.carry(pi)
        Sf, qf = sys.step(Sf, qf, pi)
        S_mode, q_mode = mom.per_mode()
        assert np.abs(S_mode - Sf).max() <= 1e-12 * np.abs(Sf).max()
        assert np.abs(q_mode - qf).max() <= 1e-12 * np.abs(qf).max()
    assert np.abs(mom.second() - ref).max() <= 1e-9 * np.abs(ref).max()  # settled by now
    assert Split.of(dataclasses.replace(sys, c=sys.c + np.eye(6, 7)), a, b) is None


def test_none_that_no_attack_reaches_has_no_stale_copy():
    """Shrunk from tests/test_conformance.py: compensation "none" without an attack has no d_0
    state (a copy is never stale), and check raised KeyError ('d0',) there."""
    text = (
        SMALL.replace("probability = 0.4", "probability = 0.0").replace(
            "A = [[1.05]]", "A = [[0.95]]"
        )
        + '[protocol]\ncompensation = "none"\n'
    )
    sc = parse_scenario(text, "none.toml")
    res = exact_floor(sc)
    assert res.method == "exact" and res.modes == 1
    assert res.floor == pytest.approx(attack_free_floor(sc), rel=1e-9)


def test_product_in_column_blocks_equals_the_matmul():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((27, 27))
    B = rng.standard_normal((27, 3 * ONE_THREAD_MNK // 27**2 + 7))  # three blocks and a rest
    assert np.array_equal(_product(A, B[:, :50]), A @ B[:, :50])
    assert np.allclose(_product(A, B), A @ B, rtol=1e-13, atol=1e-13)
