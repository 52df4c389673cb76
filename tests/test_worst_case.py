"""The worst attacker within the burst bound (agents/worst_case.py, agents/path_complete.py)
against independent computations: every admissible periodic schedule enumerated by brute
force on small loops, the attack-free spectral radii of Theorem 1 at d = 0, the certificate's
own promise on every product, and the random attacker's exact mean-square growth."""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np
import pytest

import testudo
from testudo.agents import closure_mjls, path_complete
from testudo.agents import worst_floor as worst_floor_module
from testudo.agents.dos import AttackModel
from testudo.agents.exact_floor import attack_units, closure_system, exact_floor
from testudo.agents.theory import check_theorem1, steady_state_kalman
from testudo.agents.transform import DelayFreeTransform
from testudo.agents.worst_case import (
    WorstCaseError,
    support_scenario,
    worst_case,
)
from testudo.agents.worst_floor import worst_floor
from testudo.frontend.cli import main
from testudo.model.errors import CommandError
from testudo.model.messages import SwitchModel

SEED = 3  # the random switched systems of the certificate's test


def small(followers: int, d: int, *, comp: str = "predict", targets=None, scope="receiver",
          a: float = 1.05, gains=(0.5, 1.0, 0.7)) -> testudo.Scenario:  # fmt: skip
    """A chain 0 -> 1 -> ... with 2 -> 1 reporting back: scalar agents, no delays."""
    edges = [[k, k + 1] for k in range(followers)] + [[2, 1]]
    attack = {"probability": 0.5, "max_burst": d, "scope": scope}
    if targets is not None:
        attack["targets"] = targets
    return testudo.Scenario.from_arrays(
        A=[[a]], B=[[1.0]], C=[[1.0]], Q=[[1e-3]], R=[[1e-3]], leader_x0=[0.0],
        follower_x0=[[1.0 + k] for k in range(followers)],
        gains=[[[g]] for g in gains[:followers]], edges=edges, attack=attack,
        protocol={"compensation": comp},
    )  # fmt: skip


def admissible(p: int, d: int) -> np.ndarray:
    """[sequence, step] run lengths of every binary sequence of period p whose bursts,
    repeated, are at most d (the run length r_t: attacked steps in a row ending at t)."""
    out = []
    for bits in itertools.product((0, 1), repeat=p):
        if all(bits):
            continue
        twice = bits + bits
        r, runs = 0, []
        for b in twice:
            r = r + 1 if b else 0
            runs.append(r)
        if max(runs) <= d:
            out.append(runs[p:])
    return np.array(out, dtype=np.int64).reshape(-1, p)


def brute_force(sc: testudo.Scenario, L: int) -> float:
    """The best rho(product)^(1/p) over every admissible periodic schedule of period p <= L,
    on the whole loop's jump matrices (no search, no blocks, no graph); one schedule per
    rotation class (rho is the same for every rotation)."""
    sup = support_scenario(sc)
    dyn = sup.dynamics
    K, _ = steady_state_kalman(np.array(dyn.A), DelayFreeTransform(dyn).C_bar,
                               np.array(dyn.Q), np.array(dyn.R))  # fmt: skip
    M = closure_system(sup, tuple(range(1, sup.n_followers + 1)), K).M
    units = attack_units(sup)
    sizes = [len(u.chain.hit) for u in units]
    best = 0.0
    for p in range(1, L + 1):
        per = admissible(p, sc.attack.max_burst)
        grids = np.meshgrid(*[np.arange(len(per))] * len(units), indexing="ij")
        runs = [per[g.ravel()] for g in grids]  # per unit [schedule, step]
        symbol = sum((r > 0).astype(np.int64) << k for k, r in enumerate(runs))
        base = 2 ** len(units)
        code = [sum(np.roll(symbol, -s, axis=1)[:, t] * base ** (p - 1 - t) for t in range(p))
                for s in range(p)]  # fmt: skip
        first = code[0] == np.min(code, axis=0)  # the least rotation of its class
        modes = np.ravel_multi_index([r[first] for r in runs], sizes)  # [schedule, step]
        prod = np.broadcast_to(np.eye(M.shape[1]), (len(modes), *M.shape[1:])).copy()
        for t in range(p):
            prod = M[modes[:, t]] @ prod
        best = max(best, float(np.abs(np.linalg.eigvals(prod)).max() ** (1 / p)))
    return best


def replay_rate(sc: testudo.Scenario, witness: dict) -> float:
    """rho(product)^(1/period) of the witness schedule on the whole loop's jump matrices."""
    sup = support_scenario(sc)
    dyn = sup.dynamics
    K, _ = steady_state_kalman(np.array(dyn.A), DelayFreeTransform(dyn).C_bar,
                               np.array(dyn.Q), np.array(dyn.R))  # fmt: skip
    M = closure_system(sup, tuple(range(1, sup.n_followers + 1)), K).M
    units = attack_units(sup)
    p = witness["period"]
    hit = {(row["receiver"],): set(row["steps"]) for row in witness["attacked"]}
    runs = []
    for u in units:
        steps = hit.get((u.edges[0][0],), set())
        r, seq = 0, []
        for t in range(2 * p):
            r = r + 1 if t % p in steps else 0
            seq.append(r)
        runs.append(seq[p:])
    prod = np.eye(M.shape[1])
    for t in range(p):
        prod = (
            M[np.ravel_multi_index([r[t] for r in runs], [len(u.chain.hit) for u in units])] @ prod
        )
    return float(np.abs(np.linalg.eigvals(prod)).max() ** (1 / p))


BROKEN = (0.6, 1.0, 0.5)  # with a = 1.2: Theorem 1 holds, the random attacker decays
CASES = [  # followers, d, compensation, targets, L, a, gains
    (2, 1, "predict", None, 12, 1.05, (0.5, 1.0)),
    (2, 1, "hold", None, 12, 1.2, BROKEN),
    (2, 1, "none", None, 12, 0.9, (0.5, 1.0)),
    (2, 2, "predict", None, 10, 1.2, BROKEN),
    (2, 3, "predict", None, 10, 1.05, (0.5, 1.0)),
    (3, 1, "predict", [1, 3], 12, 1.2, BROKEN),
    (3, 2, "hold", [2, 3], 10, 1.05, (0.5, 1.0, 0.7)),
    (3, 3, "predict", [2], 12, 1.2, BROKEN),
]


@pytest.mark.parametrize(("followers", "d", "comp", "targets", "L", "a", "gains"), CASES)
def test_bounds_against_every_admissible_schedule(followers, d, comp, targets, L, a, gains):
    sc = small(followers, d, comp=comp, targets=targets, a=a, gains=gains)
    wc = worst_case(sc, cycle_length=L)
    best = brute_force(sc, L)
    assert wc.cycle_length_max == L
    assert wc.rho_low == pytest.approx(best, rel=1e-9)
    assert wc.rho_up >= wc.rho_low
    assert replay_rate(sc, wc.witness.to_dict()) == pytest.approx(wc.rho_low, rel=1e-9)


@pytest.mark.parametrize("name", ["paper-example-1-robust", "formation-wedge"])
def test_no_attack_gives_the_attack_free_spectral_radius(name):
    sc = testudo.load_scenario(name).replace(attack={"max_burst": 0})
    th = check_theorem1(sc)
    wc = worst_case(sc)
    expected = max(th.rho_closed_loop, th.rho_observer)
    assert wc.rho_low == pytest.approx(expected, abs=1e-9)
    assert wc.rho_up == pytest.approx(expected, abs=1e-9)
    assert wc.method_up == "exact" and wc.modes == 1


def test_the_certificate_bounds_every_product():
    """||R_v P R_u^-1|| <= gamma per step, so ||product|| <= ||R_end^-1|| gamma^L ||R_start||
    along every walk of the graph (here all walks of length 8 of a 3-node cycle graph)."""
    rng = np.random.default_rng(SEED)
    M = rng.standard_normal((3, 3, 3)) * 0.5
    G = np.array([[1, 1, 0], [0, 0, 1], [1, 0, 1]], dtype=bool)
    cert, note = path_complete.certify(M, G, 0.0, float(np.linalg.norm(M, 2, axis=(1, 2)).max()))
    assert cert is not None, note
    assert path_complete.certified_gamma(M, G, cert.R) == pytest.approx(cert.gamma)
    L = 8
    for walk in itertools.product(range(3), repeat=L + 1):
        if not all(G[a, b] for a, b in itertools.pairwise(walk)):
            continue
        prod = np.eye(3)
        for v in walk[:-1]:
            prod = M[v] @ prod
        R0, R1 = cert.R[walk[0]], cert.R[walk[-1]]
        bound = np.linalg.norm(np.linalg.inv(R1), 2) * cert.gamma**L * np.linalg.norm(R0, 2)
        assert np.linalg.norm(prod, 2) <= bound * (1 + 1e-9)


def test_a_missing_solver_names_the_extra_and_the_lower_bound_still_runs(monkeypatch):
    sc = small(2, 1)
    with_sdp = worst_case(sc)
    monkeypatch.setitem(sys.modules, "cvxpy", None)  # import cvxpy raises ImportError
    without = worst_case(sc)
    assert "testudo[worst-case]" in without.note and without.method_up == "norms"
    assert without.rho_low == pytest.approx(with_sdp.rho_low, rel=1e-12)
    assert without.rho_up >= without.rho_low


def test_unbounded_and_oversized_attacks_are_refused_in_one_line(monkeypatch):
    sc = small(2, 1)
    windowed = sc.replace(attack={"windows": [{"agents": [1], "start": 3, "stop": 9}]})
    with pytest.raises(WorstCaseError, match=r"^the worst case is unbounded: attack.windows"):
        worst_case(windowed)
    monkeypatch.setattr("testudo.agents.worst_case.MAX_MODES", 2)
    with pytest.raises(WorstCaseError, match=r"4 modes \(limit 2\) and \d+ states \(limit"):
        worst_case(sc)


def test_mean_square_instability_has_an_admissible_path():
    """Where the random attacker is mean-square unstable, some admissible schedule grows: the
    MJLS's E||x||^2 averages ||product x||^2 over admissible walks, so rho_up >= sqrt(growth)
    always, and here the search finds the growing cycle (rho_low >= 1)."""
    sc = small(2, 2, a=1.2, gains=(0.4, 1.0))
    growth = exact_floor(sc, settle=False).ms_growth
    assert check_theorem1(sc).schur and growth >= 1
    wc = worst_case(sc)
    assert wc.rho_low >= 1 and wc.kind == "broken"
    assert wc.rho_up >= np.sqrt(growth) * (1 - 1e-9)
    assert wc.bernoulli_growth == pytest.approx(np.sqrt(growth))


def test_check_json_holds_the_library_result(tmp_path, capsys):
    sc = small(2, 2, a=1.2, gains=BROKEN)
    path = tmp_path / "broken.toml"
    path.write_text(sc.to_toml())
    assert main(["check", "--json", "--worst-case", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)["worst_case"]
    lib = testudo.worst_case(path).to_dict()
    assert out.pop("seconds") > 0 and lib.pop("seconds") > 0
    assert out == lib
    assert lib["kind"] == "broken" and lib["verdict"].startswith("broken: this schedule, with ")
    assert set(lib) >= {"rho_low", "rho_up", "method_up", "cycle_length_max", "modes", "states",
                        "witness", "bernoulli_growth", "theorem1"}  # fmt: skip
    assert main(["check", "--json", str(path)]) == 0  # without the flag: no key, as before
    assert "worst_case" not in json.loads(capsys.readouterr().out)
    assert main(["check", "--worst-case", str(path)]) == 0
    text = capsys.readouterr().out
    assert "verdict: broken: this schedule" in text and "the random attacker: RMS" in text


def test_check_refuses_an_unbounded_attack_in_one_line(tmp_path, capsys):
    sc = small(2, 1).replace(attack={"windows": [{"agents": [2], "start": 0, "stop": 50}]})
    path = tmp_path / "windows.toml"
    path.write_text(sc.to_toml())
    assert main(["check", "--worst-case", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "the worst case is unbounded: attack.windows ignore the burst bound" in err
    assert str(path) in err


def test_the_written_witness_grows_at_rho_low_in_simulate(tmp_path, capsys):
    sc = small(2, 2, a=1.2, gains=BROKEN)
    path, out = tmp_path / "broken.toml", tmp_path / "witness.toml"
    path.write_text(sc.to_toml())
    assert main(["check", "--worst-case", "--json", "--write-attack", str(out), str(path)]) == 0
    wc = json.loads(capsys.readouterr().out)["worst_case"]
    assert wc["written"] == str(out) and wc["kind"] == "broken"
    written = testudo.load_scenario(out)
    assert written.attack.probability == 0 and len(written.attack.schedule) >= 1
    period = wc["witness"]["period"]
    steps = 40 * period
    ms = testudo.simulate(written.with_overrides(steps=steps), runs=1, frame="leader").ms[0]
    late = np.log(ms[steps // 2 :: period])  # once a period, over the second half
    rate = np.exp(np.polyfit(np.arange(len(late)) * period, late, 1)[0] / 2)  # ||e|| per step
    assert rate == pytest.approx(wc["rho_low"], rel=0.01)


def test_a_schedule_beyond_the_bound_is_refused_at_load():
    sc = small(2, 2)
    row = {"agents": [1], "period": 5, "steps": [0, 1, 2]}
    with pytest.raises(testudo.ScenarioError, match=r"attack.schedule\[0\].steps: a burst of 3 "
                       r"attacked steps exceeds max_burst = 2 \(ignore_bound = true"):  # fmt: skip
        sc.replace(attack={"schedule": [row]})
    wrap = {"agents": [2], "period": 4, "steps": [0, 2, 3]}  # 2, 3 then 0 of the next period
    with pytest.raises(testudo.ScenarioError, match="a burst of 3 attacked steps"):
        sc.replace(attack={"schedule": [wrap]})
    ok = sc.replace(attack={"schedule": [{**row, "ignore_bound": True}, {**wrap, "repeat": 1}]})
    s0, s1 = ok.attack.schedule
    assert [s0.active(k) for k in range(7)] == [True, True, True, False, False, True, True]
    assert [s1.active(k) for k in range(6)] == [True, False, True, True, False, False]


def test_where_rho_up_is_below_one_every_monte_carlo_run_stays_bounded():
    sc = small(2, 3, gains=(0.5, 1.0))
    wc = worst_case(sc, cycle_length=8)
    assert wc.kind == "stable" and wc.rho_up < 1
    floor = exact_floor(sc, settle=False).floor
    ms = testudo.simulate(sc, runs=40, steps=600, frame="leader").ms
    assert np.isfinite(ms).all()
    assert ms[:, 300:].max() < 50 * floor  # every run, not the mean: a noise floor, no growth


@pytest.mark.parametrize(("d", "comp", "T"), [(1, "predict", 8), (2, "hold", 7), (1, "none", 8)])
def test_the_finite_horizon_worst_equals_every_schedule_enumerated(d, comp, T):
    sc = small(2, d, comp=comp, a=1.2 if comp != "none" else 0.9, gains=BROKEN)
    got = worst_floor(sc, T, beam=10**6)
    assert got.method == "exact"
    sup = support_scenario(sc)
    every = tuple(range(1, sup.n_followers + 1))
    fam = closure_mjls.ClosureFamily.of(sup, every)
    _, _, layout, s = closure_mjls.closure_layout(sup, every)
    x0 = closure_mjls.initial_state(sup, layout, s)
    e = np.concatenate([np.arange(s)[sl] for sl in fam.e_index.values()])
    systems = [fam.at(K) for K in worst_floor_module.gains(sup, T)]
    units = attack_units(sup)
    per = []  # every binary sequence of length T with runs <= d, from counters at 0
    for bits in itertools.product((0, 1), repeat=T):
        r, runs = 0, []
        for b in bits:
            r = r + 1 if b else 0
            runs.append(r)
        if max(runs) <= d:
            per.append(runs)
    best, where = 0.0, None
    for combo in itertools.product(per, repeat=len(units)):
        S, q = np.outer(x0, x0), x0
        for k, step in enumerate(systems):
            m = np.ravel_multi_index([c[k] for c in combo], [d + 1] * len(units))
            M, c, W = step.M[m], step.c[m], step.W[m]
            Mq = M @ q
            S = M @ S @ M.T + np.outer(Mq, c) + np.outer(c, Mq) + np.outer(c, c) + W
            q = Mq + c
        value = float(np.trace(S[np.ix_(e, e)])) / sup.n_followers
        if value > best:
            best, where = value, combo
    assert got.ms_error == pytest.approx(best, rel=1e-10)
    want = {
        (u.edges[0][0],): tuple(t for t, r in enumerate(w) if r)
        for u, w in zip(units, where, strict=True)
    }
    assert dict(got.schedule) == {k: v for k, v in want.items() if v}
    assert got.random_ms_error is not None and got.random_ms_error <= got.ms_error


def test_a_schedule_is_switched_live_like_a_model():
    sc = small(2, 2).replace(
        attack={"probability": 0.0, "schedule": [{"agents": [1, 2], "period": 3, "steps": [1]}]}
    )
    model = AttackModel(sc)
    assert [model.decide(k).attacked for k in range(3)] == [(), (1, 2), ()]
    model.apply(SwitchModel(model="schedule[0]", on=False, target=2))
    assert [model.decide(k).attacked for k in range(3, 6)] == [(), (1,), ()]
    assert model.decide(6).droppers(0) == []  # edge 0 -> 1 at a step off the pattern
    assert model.decide(7).droppers(0) == ["schedule"]  # the record's name for its drops
    model.apply(SwitchModel(model="schedule[0]", on=False))
    assert [model.decide(k).attacked for k in range(8, 11)] == [(), (), ()]
    with pytest.raises(CommandError, match=r"target: schedule\[0\] does not reach agent 3"):
        model.apply(SwitchModel(model="schedule[0]", on=True, target=3))
