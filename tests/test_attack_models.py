"""The fault models beyond Bernoulli: their laws, their bounds, delay semantics, bad input."""

from __future__ import annotations

import itertools
import json
import re
import subprocess
import sys

import numpy as np
import pytest
import scipy.stats
from conftest import ROOT

from testudo.agents.attack_models import BudgetAttack, DelayDraw, GilbertElliott
from testudo.agents.attack_theory import attacked_growth, exact_growth
from testudo.agents.batched import simulate_batch
from testudo.agents.core import AgentCore
from testudo.agents.delivery import Links
from testudo.agents.dos import AttackModel
from testudo.agents.measures import noise_floor
from testudo.agents.noise import Stream, stream
from testudo.agents.robust_design import AttackedLoop, Chain, design_attack_aware, write_robust
from testudo.agents.simulate import run_once
from testudo.agents.sweep import sweep_markov
from testudo.analysis.metrics import analyse
from testudo.analysis.reader import read_run
from testudo.model.attack_config import BudgetDoS, DelayModel, MarkovLoss, Reach
from testudo.model.errors import CommandError, ScenarioError
from testudo.model.messages import Packet, SwitchModel, TuneModel
from testudo.model.scenario import parse_scenario
from testudo.network.simulated import record_run

EX1 = (ROOT / "scenarios" / "paper-example-1.toml").read_text()
EVERYONE = Reach("receiver", (1,), (), 0, None)


def with_models(tail: str, base: str = EX1) -> str:
    return base.replace("probability = 0.6", "probability = 0.0") + tail


def bursts(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a 1-D bool array."""
    padded = np.concatenate([[False], lost, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return edges[1::2] - edges[::2]


@pytest.mark.slow
def test_gilbert_elliott_matches_its_closed_forms_over_100000_steps():
    cfg = MarkovLoss("ge", EVERYONE, p=0.05, r=0.4)
    T = 100_000
    proc = GilbertElliott(cfg, 1, 1)
    u = stream(Stream.MARKOV, 3, 0, 0, 1).random((T, 2))
    lost = np.array([proc.step(u[k][None, None], np.ones(1, bool))[0, 0] for k in range(T)])
    pi = cfg.loss_rate
    assert pi == pytest.approx(0.05 / 0.45)
    # the loss indicator is a two-state chain: its variance of the mean has the factor
    # (1 + lambda) / (1 - lambda), lambda = 1 - p - r the chain's second eigenvalue
    lam = 1 - cfg.p - cfg.r
    se = np.sqrt(pi * (1 - pi) / T * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - pi) < 3 * se
    runs = bursts(lost)
    assert abs(runs.mean() - cfg.mean_burst) < 3 * runs.std() / np.sqrt(len(runs))
    # burst lengths are geometric: P(L = l) = r (1 - r)^(l - 1); chi-square over 1..12, 13+
    top = 13
    observed = np.array([np.sum(runs == k) for k in range(1, top)] + [np.sum(runs >= top)])
    law = np.array([cfg.r * (1 - cfg.r) ** (k - 1) for k in range(1, top)] + [(1 - cfg.r) ** 12])
    chi2, p_value = scipy.stats.chisquare(observed, law * len(runs))
    assert p_value > 0.01, (chi2, observed)


def test_gilbert_elliott_with_leaky_states_matches_the_stationary_loss():
    cfg = MarkovLoss("ge", EVERYONE, p=0.2, r=0.3, loss_good=0.1, loss_bad=0.7)
    proc = GilbertElliott(cfg, 4000, 1)
    rng = stream(Stream.MARKOV, 5, 0, 0, 1)
    for _ in range(200):  # to stationarity
        proc.step(rng.random((4000, 1, 2)), np.ones(1, bool))
    lost = np.mean(
        [proc.step(rng.random((4000, 1, 2)), np.ones(1, bool)).mean() for _ in range(50)]
    )
    assert cfg.loss_rate == pytest.approx(0.6 * 0.1 + 0.4 * 0.7)
    assert abs(lost - cfg.loss_rate) < 4 * np.sqrt(0.5 * 0.5 / (4000 * 50) * 5)


def windows_hold(a: np.ndarray, kappa: float, T: float, eta: float, tau_d: float) -> tuple:
    """Over every window [s, t): the largest excess of attacked steps over kappa + (t - s)/T,
    and of onsets over eta + (t - s)/tau_D (an exhaustive, independent check)."""
    onset = a & ~np.concatenate([[False], a[:-1]])
    ca = np.concatenate([[0], np.cumsum(a)])
    co = np.concatenate([[0], np.cumsum(onset)])
    worst_a = worst_o = -np.inf
    n = len(a)
    for length in range(1, n + 1):
        na = ca[length:] - ca[:-length]
        no = co[length:] - co[:-length]
        worst_a = max(worst_a, float(na.max()) - length / T - kappa)
        worst_o = max(worst_o, float(no.max()) - length / tau_d - eta)
    return worst_a, worst_o


@pytest.mark.parametrize(
    ("strategy", "kappa", "T", "eta", "tau_d"),
    [("greedy", 3, 4.0, 1, 20.0), ("random", 2, 2.5, 2, 6.0), ("greedy", 1, 1.5, np.inf, np.inf)],
)
def test_budget_holds_both_bounds_over_every_window(strategy, kappa, T, eta, tau_d):
    cfg = BudgetDoS("b", EVERYONE, kappa, T, eta, tau_d, strategy, 0.6)
    proc = BudgetAttack(cfg, 1, 1)
    u = stream(Stream.BUDGET, 11, 0, 0, 1).random((10_000, 1))
    a = np.array([proc.step(u[k][None, None], np.ones(1, bool))[0, 0] for k in range(10_000)])
    worst_a, worst_o = windows_hold(a, kappa, T, eta, tau_d)
    assert worst_a <= 1e-6 and worst_o <= 1e-6
    if strategy == "greedy" and not np.isfinite(tau_d):
        # greedy reaches the duration bound: the long-run share is 1/T, and some window
        # comes within one step of kappa + length/T
        assert abs(a.mean() - 1 / T) < 2e-3
        assert worst_a > -1.0
    assert a.any()


def test_greedy_budget_reaches_the_duration_bound_when_frequency_allows():
    # bursts of kappa + 1 - 1/T ... steps, onsets limited: the frequency budget binds, and
    # the greedy attacker still uses all of it
    cfg = BudgetDoS("b", EVERYONE, 3, 4.0, 1, 20.0)
    proc = BudgetAttack(cfg, 1, 1)
    a = np.array([proc.step(np.zeros((1, 1, 1)), np.ones(1, bool))[0, 0] for _ in range(10_000)])
    worst_a, worst_o = windows_hold(a, 3, 4.0, 1, 20.0)
    assert worst_o > -1.0  # the onsets' budget is used up to within one onset
    assert worst_a > -1.0  # and within every burst the duration budget too


def test_delay_draws_follow_their_laws():
    u = stream(Stream.DELAY, 2, 0, 0, 1, 2).random((200_000, 1, 1))
    on = np.ones(1, bool)
    geo = DelayDraw(DelayModel("d", EVERYONE, "geometric", 0, 50, 1.5), 1, 1).step(
        u[:, :, 0, None], on
    )
    assert abs(geo.mean() - 1.5) < 0.02  # the cap at 50 cuts off (0.6)^51 of the mass
    q = 1.5 / 2.5
    for t in range(4):
        assert np.mean(geo == t) == pytest.approx((1 - q) * q**t, abs=4e-3)
    uni = DelayDraw(DelayModel("d", EVERYONE, "uniform", 0, 4), 1, 1).step(u[:, :, 0, None], on)
    np.testing.assert_allclose(np.bincount(uni.ravel()) / uni.size, 0.2, atol=4e-3)
    fixed = DelayDraw(DelayModel("d", EVERYONE, "fixed", 2), 1, 1).step(u[:, :, 0, None], on)
    assert (fixed == 2).all()


DELAYED = """
[[attack.delay]]
max_steps = 4
distribution = "uniform"
[[attack.markov]]
p = 0.2
r = 0.5
targets = [2, 4]
"""


def test_each_packet_used_is_the_newest_arrived_and_its_age_is_its_tau():
    sc = parse_scenario(with_models(DELAYED), "delayed.toml").with_overrides(steps=120)
    pairs = Links.of(sc).pairs
    taus: dict[tuple[int, int, int], int] = {}  # (sender, receiver, step) -> tau drawn
    arrived: dict[tuple[int, int], list[int]] = {}  # (sender, receiver) -> steps delivered
    used: dict[tuple[int, int], int] = {}  # the newest step delivered so far

    def on_step(rec):
        k = rec.step
        for e, (s, r) in enumerate(pairs):
            taus[(s, r, k)] = int(rec.decision.tau[e])
        for b in rec.inboxes:
            for p in b.delivered:
                assert k - p.step == taus[(p.sender, b.receiver, p.step)]  # age = its tau
                arrived.setdefault((p.sender, b.receiver), []).append(p.step)
                used[(p.sender, b.receiver)] = max(used.get((p.sender, b.receiver), -1), p.step)
            for s, t in b.delayed:
                assert taus[(s, b.receiver, k)] == t
        # what each receiver's predictor holds is the newest packet that had arrived
        for c in cores:
            for (s, r), step in used.items():
                if r == c.id:
                    assert c.predictor._tracks[s].received_step == step

    cores = []
    original = AgentCore.__init__

    def spy(self, *args, **kwargs):
        original(self, *args, **kwargs)
        cores.append(self)

    AgentCore.__init__ = spy
    try:
        run_once(sc, on_step=on_step)
    finally:
        AgentCore.__init__ = original
    assert max(taus.values()) == 4 and len(cores) == len(sc.agents)
    # jitter reorders: some packet arrived after a newer one from the same sender
    assert any(any(b < a for a, b in itertools.pairwise(v)) for v in arrived.values())


def test_the_predictor_keeps_the_newest_packet_and_ignores_older_ones():
    sc = parse_scenario(with_models(DELAYED), "delayed.toml")
    core = AgentCore(sc, 1)
    for _ in range(6):
        core.sense()
        core.act()
        core.advance()
    x = [1.0] * sc.dynamics.n
    u = [0.0] * sc.dynamics.m
    core.sense()
    newest = Packet(4, 2, x, u)
    core.act(
        [Packet(2, 2, [9.0] * sc.dynamics.n, u), newest, Packet(3, 2, [7.0] * sc.dynamics.n, u)]
    )
    track = core.predictor._tracks[2]
    assert track.received_step == 4
    core.advance()
    core.sense()
    core.act([Packet(3, 2, [5.0] * sc.dynamics.n, u)])  # older than the one used: ignored
    assert core.predictor._tracks[2].received_step == 4
    # its estimate is packet 4 predicted forward by its age with (7): A^3 x + ... at step 7
    A, drive = np.array(sc.dynamics.A), core.predictor._B_bar @ np.array(sc.leader_input)
    want = np.array(x)
    for _ in range(7 - 4):
        want = A @ want + drive
    np.testing.assert_array_equal(core.predictor.estimate(2, 7), want)


@pytest.mark.parametrize(
    "tail",
    [
        DELAYED,
        '[[attack.budget]]\nkappa = 2\nT = 3.0\nstrategy = "random"\nprobability = 0.4\n',
        '[[attack.markov]]\nmean_loss = 0.2\nmean_burst = 2\nscope = "link"\n'
        "links = [[2, 1], [1, 2]]\nstart = 10\nstop = 60\n",
    ],
)
def test_the_batched_engine_equals_the_per_agent_loop_for_each_model(tail):
    sc = parse_scenario(with_models(tail), "m.toml").with_overrides(steps=80)
    batch = simulate_batch(sc, 3, trajectories=True)
    for r in range(3):
        ref = run_once(sc, run=r)
        np.testing.assert_allclose(batch.x[r], ref.x, rtol=1e-9, atol=1e-9)  # to rounding
        np.testing.assert_array_equal(batch.attacked[r], ref.attacked)
        np.testing.assert_array_equal(batch.dropped[r], ref.dropped)
    assert batch.dropped.sum() > 0


MK, BU, DE = "[[attack.markov]]\n", "[[attack.budget]]\n", "[[attack.delay]]\n"
M0, B0, D0 = r"attack\.markov\.0\.", r"attack\.budget\.0\.", r"attack\.delay\.0\."
M_, B_, D_ = r"attack\.markov\[0\]", r"attack\.budget\[0\]", r"attack\.delay\[0\]"
LINK = 'scope = "link"\n'
BAD = [
    (MK + "p = 1.5\nr = 0.2\n", M0 + "p: .*less than or equal to 1"),
    (MK + "p = -0.1\nr = 0.2\n", M0 + "p: .*greater than or equal to 0"),
    (MK + "p = 0.1\n", M_ + ": give p and r"),
    (MK + "mean_loss = 0.9\nmean_burst = 1\n", M_ + r"\.mean_loss: .*p = 9 > 1"),
    (BU + "kappa = 1\nT = 0\n", B0 + "T: .*greater than 0"),
    (DE + "steps = -1\n", D0 + "steps: .*greater than or equal to 0"),
    (DE + 'max_steps = 3\ndistribution = "geometric"\n', D_ + r"\.mean: "),
    (MK + "p = 0.1\nr = 0.2\nburst = 3\n", M0 + "burst: unknown key"),
    ("[[attack.gremlin]]\np = 0.1\n", r"attack\.gremlin: unknown key"),
    (MK + "p = 0.1\nr = 0.2\ntargets = [9]\n", M_ + r"\.targets: 9 is not a follower"),
    (BU + "kappa = 1\nT = 2\n" + LINK + "links = [[5, 1]]\n", B_ + r"\.links: \[5, 1\] is not"),
    (DE + "steps = 1\nstart = 5\nstop = 5\n", D_ + r"\.stop: must be after start"),
    (MK + 'p = 0.1\nr = 0.2\nname = "forced"\n', M_ + r"\.name: 'forced' is taken by another"),
    (
        MK + 'p = 0.1\nr = 0.2\nname = "jam"\n' + DE + 'steps = 1\nname = "jam"\n',
        D_ + r"\.name: 'jam' is taken by another model",
    ),
    (
        MK + 'p = 0.1\nr = 0.2\nname = "jam"\n[[attack.inject]]\nvalue = [0.0, 0.0, 0.0, 0.0]\n'
        'name = "jam"\n',
        r"attack\.inject\[0\]\.name: 'jam' is taken by another model",
    ),
]


@pytest.mark.parametrize(("tail", "match"), BAD)
def test_bad_model_keys_name_the_file_and_the_key(tail, match):
    with pytest.raises(ScenarioError, match=r"^bad\.toml: " + match):
        parse_scenario(with_models(tail), "bad.toml")


@pytest.mark.process
def test_bad_model_input_is_one_line_and_exit_status_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(with_models("[[attack.budget]]\nkappa = 1\nT = -2\n"))
    for cmd in ("check", "simulate"):
        proc = subprocess.run(
            [sys.executable, "-P", "-m", "testudo", cmd, str(path)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and "attack.budget.0.T" in lines[0]


LEAKY = "\n[[attack.markov]]\np = 0.3\nr = 0.6\nloss_good = 0.1\nloss_bad = 0.6\n"


@pytest.mark.slow
@pytest.mark.parametrize("tail", ["\n[[attack.markov]]\np = 0.1\nr = 0.6\n", LEAKY])
def test_markov_jump_growth_matches_a_monte_carlo(tail):
    base = (ROOT / "scenarios" / "paper-example-1-designed.toml").read_text()
    sc = parse_scenario(re.sub(r"probability = [0-9.]+", "probability = 0.0", base) + tail, "m")
    exact = exact_growth(sc)
    mc = attacked_growth(sc, paths=2000, steps=300, seed=1)
    assert exact is not None and mc == pytest.approx(exact, abs=2e-3)


def test_the_jump_system_with_bernoulli_chains_is_the_old_one():
    sc = parse_scenario((ROOT / "scenarios" / "paper-example-1-designed.toml").read_text(), "d")
    gains = [np.array(a.gain) for a in sc.agents[1:]]
    assert exact_growth(sc) == pytest.approx(
        np.sqrt(AttackedLoop.of(sc).ms_growth(gains)), rel=1e-9
    )


def test_a_leaky_gilbert_elliott_chain_has_the_stationary_loss_of_the_closed_form():
    chain = Chain.gilbert_elliott(0.3, 0.6, 0.1, 0.6)
    vals, vecs = np.linalg.eig(chain.P.T)
    pi = np.real(vecs[:, np.argmin(np.abs(vals - 1))])
    pi /= pi.sum()
    assert float(pi[chain.hit].sum()) == pytest.approx(
        MarkovLoss("m", EVERYONE, 0.3, 0.6, 0.1, 0.6).loss_rate
    )


@pytest.mark.process
def test_check_reports_every_model_in_closed_form(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text(with_models(LEAKY + "[[attack.budget]]\nkappa = 2\nT = 4.0\ntargets = [3]\n"))
    proc = subprocess.run(
        [sys.executable, "-P", "-m", "testudo", "check", str(path), "--json"],
        capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    out = json.loads(proc.stdout)
    ge, budget = out["attack_models"]
    assert ge["loss_rate"] == pytest.approx((0.6 * 0.1 + 0.3 * 0.6) / 0.9)
    assert ge["bad_share"] == pytest.approx(1 / 3) and ge["mean_burst"] is None
    assert budget["rate_bound"] == 0.25 and budget["tau_D"] is None
    assert out["attack_ms_growth_exact"] is None  # a budget model is no Markov chain
    assert out["budget_greedy_growth"] > 0 and out["attack_ms_growth"] > 0


@pytest.mark.slow
def test_the_record_holds_every_packets_fate_and_analyze_reports_each_model(tmp_path):
    tail = DELAYED + "[[attack.budget]]\nkappa = 1\nT = 3.0\ntargets = [5]\n"
    sc = parse_scenario(with_models(tail), "rec.toml").with_overrides(steps=400)
    decisions = []
    original = AttackModel.decide

    def spy(self, step):
        d = original(self, step)
        decisions.append(d)
        return d

    AttackModel.decide = spy
    try:
        record_run(sc, tmp_path / "rec.mcap")
    finally:
        AttackModel.decide = original
    run = read_run(tmp_path / "rec.mcap")
    links = Links.of(sc)
    col = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    for d in decisions:  # each delivered packet's delay is the tau drawn for it
        for e, pair in enumerate(links.pairs):
            j = col[pair]
            if run.fate[d.step, j] == 1:
                assert run.delay[d.step, j] == d.tau[e]
    assert set(np.unique(run.fate)) == {0, 1, 2} and (run.fate == 2).sum() == run.in_flight[-1]
    sent = np.cumsum(run.sent)
    assert np.all(sent == np.cumsum(run.dropped) + np.cumsum(run.delivered) + run.in_flight)
    report = {m["name"]: m for m in analyse(run)["attack_models"]}
    ge = report["markov[0]"]
    hits = np.array([[[r] in d.hits.get("markov[0]", []) for r in (2, 4)] for d in decisions])
    assert ge["measured_rate"] == pytest.approx(hits.mean())
    assert report["budget[0]"]["bounds_held"] and report["budget[0]"]["measured_rate"] > 0.3
    delivered = run.delay[run.fate == 1]
    assert sum(report["delay[0]"]["delay_histogram"]) == delivered.size


def test_live_model_commands_are_checked_by_the_files_rules():
    sc = parse_scenario(with_models(DELAYED), "live.toml")
    model = AttackModel(sc)
    with pytest.raises(CommandError, match=r"model: 'gremlin' is not a fault model .*markov\[0\]"):
        model.apply(SwitchModel("gremlin", False))
    with pytest.raises(CommandError, match=r"target: model markov\[0\] does not reach agent 1"):
        model.apply(SwitchModel("markov[0]", False, 1))
    with pytest.raises(CommandError, match=r"r: .*less than or equal to 1"):
        model.apply(TuneModel("markov[0]", {"r": 3.0}))
    with pytest.raises(CommandError, match=r"kappa: not a parameter of delay\[0\]"):
        model.apply(TuneModel("delay[0]", {"kappa": 3.0}))
    model.apply(TuneModel("delay[0]", {"max_steps": 0.0}))
    model.apply(SwitchModel("markov[0]", False, 4))
    d = model.decide(0)
    assert not d.tau.any()  # max_steps 0: nothing late any more
    for _ in range(200):
        d = model.decide(d.step + 1)
        assert [4] not in d.hits.get("markov[0]", [])


@pytest.mark.slow
def test_sweep_over_gilbert_elliott_means_equals_each_cell_run_alone():
    base = (ROOT / "scenarios" / "paper-example-1-designed.toml").read_text()
    sc = parse_scenario(base, "designed.toml").with_overrides(steps=120)
    res = sweep_markov(sc, [0.0, 0.2, 0.6], [1.0, 2.0], ["predict"], 8)
    assert res["infeasible"] == [[2, 0]]  # 0.6 in bursts of 1 needs p = 1.5
    grid = res["modes"]["predict"]["noise_floor"]
    assert grid[2][0] is None
    # the cell (0.2, 2): r = 1/2, p = 0.2 * 0.5 / 0.8, run on its own
    ge = "\n[[attack.markov]]\np = 0.125\nr = 0.5\n"
    text = re.sub(r"probability = [0-9.]+", "probability = 0.0", base) + ge
    alone = parse_scenario(text, "cell.toml").with_overrides(steps=120)
    ms = simulate_batch(alone, 8, frame=res["frame"]).ms.mean(axis=0)
    assert grid[1][1] == pytest.approx(noise_floor(ms), rel=1e-9)
    # no loss at all: every burst column is the attack-free floor
    assert grid[0][0] == pytest.approx(grid[0][1], rel=1e-12)


@pytest.mark.slow
def test_design_against_markov_loss_gives_gains_the_exact_growth_calls_stable(tmp_path):
    text = with_models("\n[[attack.markov]]\nmean_loss = 0.15\nmean_burst = 2\n")
    sc = parse_scenario(text, str(tmp_path / "ge.toml"))
    printed = exact_growth(sc)
    res = design_attack_aware(sc, restarts=0)
    written = write_robust(sc, res, tmp_path / "ge-robust.toml")
    again = exact_growth(written)  # recomputed from the written file alone
    assert printed is not None and printed > 1.0  # the printed gains grow under this loss
    assert res.stable and again == pytest.approx(np.sqrt(res.ms_growth), rel=1e-9)
    assert again < 1.0 and "Gilbert-Elliott p = 0.0882353, r = 0.5" in written.text


@pytest.mark.process
@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["attack", "--run-id", "x", "--model", "markov[0]"], "--model takes one of --on"),
        (["attack", "--run-id", "x", "--model", "m", "--on", "--set", "p=1"], "--model takes one"),
        (["attack", "--run-id", "x", "--model", "m", "--set", "p"], "expected KEY=VALUE"),
        (["attack", "--run-id", "x", "--on"], "--on, --off, --target and --set need --model"),
        (["sweep", "formation-wedge", "--mean-loss", "0:1:3"], "rates must be below 1"),
        (["sweep", "formation-wedge", "--mean-loss", "0.1", "--mean-burst", "0.5"],
         "--mean-burst: mean bursts must be >= 1"),
    ],
)  # fmt: skip
def test_model_flags_refuse_bad_use_in_one_line(argv, match):
    proc = subprocess.run(
        [sys.executable, "-P", "-m", "testudo", *argv, *(["--connect", "tcp/127.0.0.1:1"]
                                                            if argv[0] == "attack" else [])],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and match in lines[0], proc.stderr
