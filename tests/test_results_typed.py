"""The result objects: typed fields, read-only arrays, figures derived from the fields, one
trajectory type for every driver, and errors that name the argument."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import testudo
from testudo.agents.attack_theory import NetworkCheck
from testudo.agents.batched import simulate_batch
from testudo.agents.detector_theory import MEASURE_RUNS, DetectorSummary
from testudo.agents.measures import judge
from testudo.agents.precision import FloorSummary
from testudo.agents.robust_design import RobustDesign
from testudo.agents.simulate import run_once
from testudo.agents.trajectory import Trajectory
from testudo.analysis.timing import MeasuredNetwork
from testudo.api.check import CHECK_RUNS, simulated_check
from testudo.api.results import Design, SimulatedCheck, Simulation
from testudo.frontend.cli import main
from testudo.model.attacker import PluginSummary
from testudo.model.errors import ArgumentError, CoverageError
from testudo.network.simulated import record_run

SEED = 7  # any seed: the checks are identities


def _wedge(steps: int = 40):
    return testudo.load_scenario("formation-wedge").with_overrides(steps=steps, seed=SEED)


def test_a_simulation_derives_its_figures_from_its_fields():
    sc = _wedge()
    rng = np.random.default_rng(SEED)
    ms = rng.random((3, sc.run.steps))
    share = np.array([0.1, 0.2, 0.3])
    sim = Simulation(scenario=sc, ms=ms, attack_share=share, frame="absolute",
                     engine="batched", draws="reference", elapsed_s=2.0)  # fmt: skip
    got = sim.to_dict()
    mean = ms.mean(axis=0)
    tail = mean[-(sc.run.steps // 4) :]  # a stable A: every step is valid
    assert got["ms_consensus_error"] == mean.tolist()
    assert got["noise_floor"] == pytest.approx(tail.mean(), rel=1e-12)
    assert sim.noise_floor == got["noise_floor"]
    assert got["attack_rate_measured"] == pytest.approx(0.2)
    assert got["agent_steps_per_s"] == 3 * sc.run.steps * len(sc.agents) / 2.0
    assert got["runs"] == 3 and "mode" not in got and "fates_replay" not in got
    ms[0, 0] = 99.0  # the caller's array: the result holds a read-only view of it
    with pytest.raises(ValueError, match="read-only"):
        sim.ms[0, 0] = 1.0
    with pytest.raises(TypeError):
        sim.figures["runs"] = 4  # type: ignore[index]
    got["runs"] = 5  # to_dict is a copy
    assert sim.to_dict()["runs"] == 3


def test_simulate_results_are_read_only_and_their_json_is_their_dict():
    sim = testudo.simulate(_wedge(), runs=2)
    assert not sim.ms.flags.writeable and not sim.attack_share.flags.writeable
    assert sim.to_dict()["ms_consensus_error"] == pytest.approx(sim.ms.mean(axis=0).tolist())
    assert (sim.engine, sim.frame, sim.draws) == ("batched", "absolute", "reference")


def test_one_trajectory_type_serves_the_loop_the_batch_and_the_record():
    sc = _wedge(steps=12)
    one = run_once(sc, run=1)
    batch = simulate_batch(sc, 2, trajectories=True)
    assert isinstance(one, Trajectory) and isinstance(batch.trajectory, Trajectory)
    assert issubclass(testudo.RunData, Trajectory) and testudo.Run is testudo.RunData
    assert batch.trajectory.x.shape == (2, *one.x.shape) and batch.trajectory.sent is None
    np.testing.assert_allclose(batch.trajectory.z[1], one.z, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(batch.dropped[1], one.dropped)
    assert batch.x is batch.trajectory.x
    for arr in (one.x, one.attacked, one.sent, batch.ms, batch.trajectory.u):
        assert not arr.flags.writeable
    assert simulate_batch(sc, 1).trajectory is None


def test_a_design_derives_its_figures_from_its_record(tmp_path):
    res = testudo.design("paper-example-1", write=tmp_path / "d.toml")
    assert res.ok and isinstance(res, Design) and not res.gains.flags.writeable
    want = {**res.result.to_json(), "written": str(tmp_path / "d.toml"),
            "written_name": res.written_name}  # fmt: skip
    assert res.to_dict() == want
    bare = dataclasses.replace(res, written=None, written_name=None)
    assert "written" not in bare.to_dict()


def test_a_cell_the_exact_engine_does_not_cover_names_the_argument(capsys):
    sc = testudo.load_scenario("wedge-controller-paper").with_overrides(steps=20)
    with pytest.raises(ArgumentError, match=r"^engine='exact': .*controller") as info:
        testudo.sweep(sc, alpha=[0.2], max_burst=[1], runs=1, engine="exact", modes=["predict"])
    assert isinstance(info.value.__cause__, CoverageError) or info.value.__cause__ is None
    assert main(["sweep", sc.path, "--engine", "exact", "--alpha", "0.2", "--max-burst", "1",
                 "--runs", "1", "--modes", "predict"]) == 2  # fmt: skip
    last = capsys.readouterr().err.splitlines()[-1]  # after the controller's note
    assert "--engine exact: the [protocol] controller" in last and "engine=" not in last


def test_a_check_holds_typed_records_and_derives_its_figures_from_them(tmp_path):
    wedge = testudo.load_scenario("formation-wedge")
    path = tmp_path / "guarded.toml"
    path.write_text(wedge.text + '\n[protocol]\ndetector = "chi2"\nfalse_alarm = 0.01\n')
    report = testudo.check(path)
    got = report.to_dict()
    d, f = report.detector, report.floors
    assert isinstance(d, DetectorSummary) and isinstance(f, FloorSummary)
    assert got["detector"] == d.to_json()
    assert list(d.to_json()) == [x.name for x in dataclasses.fields(DetectorSummary)]
    assert d.measured_runs == MEASURE_RUNS and d.measured_packets > 0
    assert {k: got[k] for k in f.to_json()} == f.to_json()  # the floors are top-level figures
    assert f.floor_method != "exact" and f.floor_exact_per_follower is None  # the detector
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.dof_age1 = 3  # type: ignore[misc]
    plain = testudo.check(wedge)
    per = plain.floors.floor_exact_per_follower
    assert isinstance(per, tuple) and len(per) == wedge.n_followers
    assert plain.to_dict()["floor_exact_per_follower"] == list(per) and plain.detector is None


def test_check_run_gives_the_network_as_a_typed_record(tmp_path):
    rec = tmp_path / "run.mcap"
    record_run(testudo.load_scenario("formation-wedge").with_overrides(steps=40, seed=SEED), rec)
    net = testudo.check("formation-wedge", run=rec).network
    assert isinstance(net, MeasuredNetwork) and isinstance(net, NetworkCheck)
    out = net.to_json()
    head = [x.name for x in dataclasses.fields(NetworkCheck)]
    assert list(out) == [*head, "run", "mode", "worst_receiver", "sentences"]
    assert out["run"] == list(net.run) and out["sentences"] == list(net.sentences)
    assert net.mode == "lockstep" and net.bound_exceeded == (net.longest_burst > net.burst_bound)
    out["sentences"].append("x")  # to_json is a copy
    assert "x" not in net.sentences


def test_plug_in_attackers_are_typed_and_fault_model_rows_read_only():
    report = testudo.check("wedge-attacker-leadercut")
    (row,) = report.attackers
    assert isinstance(row, PluginSummary) and row.name == "leader-cut"
    want = {"name": "leader-cut", "attacker": "attackers.py:LeaderCut", "class": "LeaderCut",
            "params": {}, "sees": "nothing", "omniscient": False, "max_burst": 4,
            "budget": {"kappa": 2.0, "T": 2.0}}  # fmt: skip
    assert row.to_json() == want and report.to_dict()["attackers"] == [want]
    with pytest.raises(TypeError):
        row.params["x"] = 1  # type: ignore[index]
    hostile = testudo.check("wedge-hostile-network")
    kinds = [r["kind"] for r in hostile.attack_models]
    assert kinds == ["markov", "budget", "delay"]  # open-ended: each kind its own keys
    with pytest.raises(TypeError):
        hostile.attack_models[0]["p"] = 0.5  # type: ignore[index]
    assert hostile.to_dict()["attack_models"] == [dict(r) for r in hostile.attack_models]


def test_an_attack_aware_design_keeps_its_monte_carlo_check_typed():
    sc = _wedge(steps=40)
    gains = tuple(np.array(a.gain) for a in sc.agents[1:])
    sim = simulated_check(sc, gains, "leader")
    assert isinstance(sim, SimulatedCheck) and (sim.runs, sim.steps) == (CHECK_RUNS, 1000)
    verdict = list(judge(np.ones(3), None, "leader"))
    assert list(sim.to_json()) == ["frame", "runs", "steps", "noise_floor", *verdict]
    record = RobustDesign(gains=gains, ms_growth=0.5, start_gains=gains, start_ms_growth=0.5,
                          rho_closed_loop=0.9, groups=((1,),), group_ms_growth=(0.5,),
                          evaluations=0)  # fmt: skip
    res = Design(scenario=sc, gains=np.stack(gains), ok=True, result=record, simulated=sim)
    assert res.to_dict() == {**record.to_json(), "simulated": sim.to_json()}
    with pytest.raises(dataclasses.FrozenInstanceError):
        sim.runs = 1  # type: ignore[misc]
