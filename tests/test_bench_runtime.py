"""The runtime bench (testudo/frontend/bench/runtime, runs, wire, fleet): fleets that pass Theorem
1 for
any N, packed runs equal to the simulator, and measurements that count what they claim. No speed
thresholds: those are the bench's, not the tests'."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from testudo.agents.simulate import run_once
from testudo.agents.theory import check_theorem1, interaction_matrix
from testudo.analysis.reader import read_run
from testudo.frontend import run_processes
from testudo.frontend.bench import Context, fleet, floor, runs, runtime, wire
from testudo.frontend.bench.fleet import write_fleet
from testudo.frontend.cli import main
from testudo.logformat import names
from testudo.model.scenario import load_scenario, parse_scenario, shipped_dir
from testudo.network.clock import LEAD

pytestmark = pytest.mark.zenoh


# --- fleets -----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 6, 40])
def test_fleet_is_a_tree_whose_interaction_spectrum_is_all_ones(n):
    sc = parse_scenario(fleet.fleet_toml(n, gain=fleet.designed_gain()), "<fleet>")
    assert len(sc.agents) == n + 1
    for i in range(1, n + 1):
        assert [j for j, _ in sc.in_neighbours(i)] == [(i - 1) // fleet.FANOUT]
    M = interaction_matrix(sc)
    assert np.allclose(np.tril(M), M) and np.allclose(np.diag(M), 1.0)
    assert np.allclose(np.linalg.eigvals(M), 1.0)
    res = check_theorem1(sc)
    assert res.schur, res.failures
    # what the module relies on: A_x = I (x) A - M (x) B_bar G is block lower triangular with
    # diagonal blocks A - B_bar G, so rho(A_x) = rho(A - B_bar G) exactly, for every N. (A
    # numerical eig of A_x itself is off by ~eps^(1/depth): the eigenvalue 1 of M is defective.)
    A, BG = np.asarray(sc.dynamics.A), res.B_bar @ fleet.designed_gain()
    A_x = np.kron(np.eye(n), A) - np.kron(M, BG)
    k = A.shape[0]
    for i in range(n):
        assert np.array_equal(A_x[i * k : (i + 1) * k, i * k : (i + 1) * k], A - BG)
        assert not np.any(A_x[i * k : (i + 1) * k, (i + 1) * k :])
    assert max(abs(np.linalg.eigvals(A - BG))) < 0.9


def test_fleet_file_passes_testudo_check(tmp_path, capsys):
    path = fleet.write_fleet(12, tmp_path / "f.toml", steps=50, seed=3)
    assert load_scenario(path).run.steps == 50
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "verdict: Schur" in out and "decays" in out


def test_fleet_stays_bounded_under_its_attack():
    sc = parse_scenario(fleet.fleet_toml(6, gain=fleet.designed_gain(), steps=1500), "<fleet>")
    tr = run_once(sc)
    assert np.all(np.isfinite(tr.x)) and np.max(np.abs(tr.x[:, :, 2:])) < 10.0
    with pytest.raises(ValueError, match="n_followers: 0 < 1"):
        fleet.fleet_toml(0, gain=fleet.designed_gain())


# --- arithmetic -------------------------------------------------------------------------------


def test_steady_rate_leaves_the_warm_up_out():
    # 10 slow warm-up steps (1 s each), then 90 steps at 200 steps/s
    t, stamps = 0.0, {}
    for k in range(100):
        t += 1.0 if k <= 10 else 1 / 200
        stamps[k] = round(t * 1e9)
    assert runs.steady_rate(stamps) == pytest.approx(200.0, rel=1e-6)
    assert runs.steady_rate(stamps, warm=0.0) == pytest.approx(99 / (t - 1.0), rel=1e-6)
    with pytest.raises(ValueError, match="too few"):
        runs.steady_rate({0: 0, 1: 10})


def test_the_default_packing_keeps_small_fleets_apart_and_spreads_big_ones_over_the_cores():
    assert run_processes.default_per_process(7, 2) == 1  # one process per agent: most isolation
    assert run_processes.default_per_process(run_processes.SMALL_FLEET, 2) == 1
    per = run_processes.PROCESSES_PER_CORE
    for agents, cores in [(17, 2), (101, 2), (1001, 2), (1001, 8), (201, 1)]:
        k = run_processes.default_per_process(agents, cores)
        assert -(-agents // k) == min(agents, per * cores), (agents, cores)  # processes
    assert runs.per_process(1001) == run_processes.default_per_process(1001, os.cpu_count())


def test_figures_from_canned_measurements(tmp_path):
    ctx = Context(quick=True, scenario=tmp_path / "unused.toml")
    timing = {"agents": 7, "processes": 7, "steps": 300, "steps_recorded": 300,
              "steps_per_s": 250.0,
              "startup_s": 5.0, "wall_s": 7.0, "peak_rss_mib": 900.0}  # fmt: skip
    ctx.cache["lockstep"] = {
        "per_agent": timing,
        "packed": dict(timing, processes=1, steps_per_s=400.0),
        "cyclic": dict(timing, steps_per_s=1000.0),
        "cyclic_hub": dict(timing, steps_per_s=1200.0),
        "floor": {"steps": 300, "processes": 12, "steps_per_s": 2000.0},
        "floor_hub": {"steps": 300, "processes": 11, "steps_per_s": 2500.0},
        "floor_agent_work": {"steps": 300, "processes": 12, "steps_per_s": 1200.0},
        "bare_chain": {"steps": 10, "hops_per_step": 4, "steps_per_s": 5000.0, "hop_us_p50": 50},
    }
    ctx.cache["scale"] = {25: dict(timing, agents=26, steps_per_s=100.0)}
    ctx.cache["recorder"] = {"count": 10, "recorded": 9, "lost": 1, "bare_received": 10,
                             "recorder_msgs_per_s": 60e3, "bare_msgs_per_s": 600e3,
                             "sustained_msgs_per_s": 50e3}  # fmt: skip
    ctx.cache["proxy"] = {"samples": 5, "direct_rtt_us_p50": 100.0, "direct_rtt_us_p99": 200.0,
                          "proxy_rtt_us_p50": 300.0, "proxy_rtt_us_p99": 600.0,
                          "added_us_p50": 100.0, "added_us_p99": 200.0}  # fmt: skip
    f = runtime.lockstep_steps_per_s(ctx)
    assert (f.value, f.baseline, f.ratio) == (250.0, 5000.0, 0.05) and "400 steps/s" in f.note
    r = runtime.lockstep_ratio_to_bare_chain(ctx)
    assert r.value == pytest.approx(0.05) and "1 in 20" in r.note and "1 in 12" in r.note
    c = runtime.lockstep_cyclic_steps_per_s(ctx)
    assert (c.value, c.baseline, c.ratio) == (1000.0, 5000.0, 0.2)
    assert "proxy in the hub: 1200 steps/s" in c.note
    cr = runtime.lockstep_cyclic_ratio_to_bare_chain(ctx)
    assert cr.value == pytest.approx(0.2) and cr.ratio == pytest.approx(0.6)
    assert "1 in 5.0" in cr.note and "the tree: 1 in 20.0" in cr.note
    assert "the messaging floor alone: 0.40" in cr.note
    fl = runtime.lockstep_cyclic_floor_steps_per_s(ctx)
    assert (fl.value, fl.baseline, fl.ratio) == (2000.0, 5000.0, 0.4)
    assert "proxy in the hub: 2500 steps/s" in fl.note and "reaches 0.50 of it" in fl.note
    rf = runtime.lockstep_cyclic_ratio_to_floor(ctx)
    assert (rf.value, rf.baseline, rf.ratio) == (0.5, 0.6, pytest.approx(0.5 / 0.6))
    fw = runtime.lockstep_cyclic_floor_agent_work_steps_per_s(ctx)
    assert (fw.value, fw.baseline, fw.ratio) == (1200.0, 2000.0, 0.6)
    assert "100 us of CPU per agent step" in fw.note and "reaches 0.50 of" in fw.note
    ctx.cache["startup"] = {"s": 3.0, "baseline_s": 1.5, "processes": 12, "all_s": [3.0, 4.0],
                            "all_baseline_s": [1.5, 2.0]}  # fmt: skip
    st = runtime.startup_s(ctx)
    assert (st.value, st.baseline, st.ratio) == (3.0, 1.5, 2.0) and "3.0/4.0 s" in st.note
    assert runtime.startup_baseline_s(ctx).value == 1.5
    n = runtime.n1000_steps_per_s(ctx)
    assert n.value == 100.0 and n.ratio == pytest.approx(0.4) and "N = 25 stands in" in n.note
    ctx.cache["scale"][25] |= {"peak_rss_mib": 1024.0, "recorded": {"state": 9, "inbox": 5},
                               "expected": {"state": 10, "inbox": 5}}  # fmt: skip
    pm = runtime.n1000_peak_mib(ctx)
    assert (pm.value, pm.baseline, pm.ratio) == (1024.0, 2048.0, 0.5)
    lost = runtime.n1000_recorder_lost(ctx)
    assert lost.value == 1.0 and lost.note == "state 9 of 10, inbox 5 of 5"
    ctx.cache["maths"] = 100.0  # steps/s on one core of 26 agents
    mf = runtime.n1000_maths_floor_steps_per_s(ctx)
    cores = os.cpu_count()
    assert (mf.value, mf.baseline, mf.ratio) == (100.0 * cores, 100.0, cores)
    assert f"x {cores} cores, 385 us per agent and step" in mf.note
    assert runtime.recorder_lost(ctx).value == 1.0
    assert runtime.recorder_msgs_per_s(ctx).ratio == pytest.approx(0.1)
    p = runtime.proxy_added_latency_us_p99(ctx)
    assert p.value == 200.0 and p.baseline == 100.0 and p.ratio == 2.0


# --- measurements on real processes ----------------------------------------------------------


@pytest.mark.parametrize("followers, proxy_in_hub", [(None, False), (3, True)])
def test_the_floor_sends_exactly_a_runs_messages_on_the_scenarios_graph(
    tmp_path, followers, proxy_in_hub
):
    path = (
        shipped_dir() / "formation-wedge.toml"
        if followers is None
        else write_fleet(followers, tmp_path / "fleet.toml")
    )
    sc, steps = load_scenario(path), 120
    res = wire.cyclic_floor(path, steps, proxy_in_hub=proxy_in_hub)
    agents, inboxes = len(sc.agents), sum(1 for r in sc.agent_ids if sc.in_neighbours(r))
    got = res["messages"]
    assert (got["packets"], got["states"]) == (steps * agents, steps * agents)
    assert (got["inboxes"], got["step"]) == (steps * inboxes, steps)
    assert got["tick"] >= steps // (LEAD // 2)  # unpaced: a tick every LEAD/2 steps
    assert res["processes"] == agents + 5 - proxy_in_hub and res["steps_per_s"] > 0


def test_spin_burns_at_least_the_cpu_it_is_given():
    for seconds in (0.0, 2e-4, 3e-3):
        t0 = time.thread_time()
        floor.spin(seconds)
        assert time.thread_time() - t0 >= seconds


def test_the_floor_with_a_stand_in_for_the_work_sends_the_same_messages():
    path, steps = shipped_dir() / "formation-wedge.toml", 60
    work = {"agent": 50, "proxy": 20, "recorder": 5}
    res = wire.cyclic_floor(path, steps, work_us=work)
    sc = load_scenario(path)
    inboxes = sum(1 for r in sc.agent_ids if sc.in_neighbours(r))
    got = res["messages"]
    assert (got["packets"], got["states"]) == (steps * len(sc.agents),) * 2
    assert (got["inboxes"], got["step"]) == (steps * inboxes, steps)
    assert res["work_us"] == work and res["steps_per_s"] > 0


def test_startup_measures_real_runs_and_their_baseline(tmp_path):
    wall, processes = runs.startup_wall(tmp_path)
    assert processes == 12  # launcher, hub, proxy, clock, recorder, 7 agents
    (run,) = tmp_path.glob("startup-*")
    assert read_run(run / "run.mcap").steps == 1 and wall > 0
    base = runs.baseline_startup(3)
    assert 0 < base < wall


def test_bare_chain_makes_its_round_trips():
    c = wire.bare_chain(200)
    assert c["hops_per_step"] == wire.HOPS == 4 and c["steps"] == 200
    assert c["steps_per_s"] > 0 and c["hop_us_p50"] > 0
    # a step is HOPS one-way hops: the rate cannot beat one hop at its median
    assert c["steps_per_s"] < 1e6 / (c["hop_us_p50"] * 0.25 * c["hops_per_step"])


def test_recorder_throughput_counts_what_is_in_the_file(tmp_path):
    sc = fleet.write_fleet(1, tmp_path / "f1.toml")
    r = wire.recorder_throughput(3000, sc, tmp_path)
    assert r["bare_received"] == 3000
    assert r["recorded"] == 3000 and r["lost"] == 0
    # the file holds exactly the published payloads, on the one key
    with open(tmp_path / "recorder-bench.mcap", "rb") as f:
        topics = {ch.topic for _, ch, _m in make_reader(f).iter_messages()}
    assert topics == {names.state("benchrec", 1)}
    assert r["recorder_msgs_per_s"] > 0 and r["sustained_msgs_per_s"] > 0


def test_proxy_latency_goes_through_the_proxy(tmp_path):
    sc = fleet.write_fleet(1, tmp_path / "f1.toml")
    p = wire.proxy_latency(100, sc)
    assert p["samples"] == 100
    assert 0 < p["proxy_rtt_us_p50"] <= p["proxy_rtt_us_p99"]
    assert 0 < p["direct_rtt_us_p50"] <= p["direct_rtt_us_p99"]
    assert p["added_us_p50"] == pytest.approx((p["proxy_rtt_us_p50"] - p["direct_rtt_us_p50"]) / 2)


def _states(mcap: Path, agents: int, steps: int) -> np.ndarray:
    x = np.full((steps, agents, 4), np.nan)
    with open(mcap, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            if ch.topic.endswith("/state"):
                obj = json.loads(m.data)
                x[obj["step"], obj["agent"]] = obj["x"]
    return x


@pytest.mark.parametrize(
    ("followers", "per_proc", "processes"), [(40, 21, 2), (200, None, None), (200, 10, 21)]
)
def test_packed_fleet_run_with_attacks_equals_the_simulator(
    tmp_path, followers, per_proc, processes
):
    """The bench's packed runs give run_once's states, bit for bit: 41 agents in 2 processes
    of 21 and 20; 201 as `testudo run` packs them by default here, and in 21 processes of 10."""
    steps = 30
    t = runs.fleet_run(followers, tmp_path, steps=steps, per_proc=per_proc)
    k = per_proc or runs.per_process(followers + 1)
    processes = processes or -(-(followers + 1) // k)
    assert (t.agents, t.processes, t.steps, t.steps_recorded) == (
        followers + 1, processes, steps, steps
    )  # fmt: skip
    assert t.steps_per_s > 0 and t.peak_rss_mib > 0 and t.startup_s > 0
    sc = load_scenario(tmp_path / f"fleet-{followers}.toml")
    ref = run_once(sc)
    assert ref.dropped.sum() > 0, "no packet dropped: a weak test"
    mcap = tmp_path / f"run-{followers}-k{k}" / "run.mcap"
    np.testing.assert_array_equal(_states(mcap, followers + 1, steps), ref.x)  # bit for bit
    assert any(runs.proxy_step_stamps(mcap))
