"""[[attack.schedule]] of receivers and of links (testudo/model/attack_schedule.py) in every
driver: the decision of agents/dos.py against the pattern itself, the batched engine against
the reference loop, a sweep cell against simulate, the dashboard's live switch, and a
real-time run over processes whose record replays bit for bit (`simulate --fates`), its
dropped packets exactly the schedule's."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT, witness_rate
from test_batched import assert_same_runs
from test_dashboard import Commands, net  # noqa: F401 - the fixture of a router and clients
from test_realtime_run import checked, done, start
from test_runtime import assert_same_states, finish, launch, leftovers, read_mcap, reference, states

import testudo
from testudo.agents.dos import AttackModel
from testudo.agents.measures import judge, noise_floor
from testudo.agents.worst_case import worst_case
from testudo.analysis.timing import fates_of
from testudo.api.simulate import simulate
from testudo.dashboard.app import DashboardApp
from testudo.dashboard.model_controls import model_label
from testudo.frontend.cli import main
from testudo.logformat import names
from testudo.model.errors import CommandError
from testudo.model.messages import SwitchModel
from testudo.model.scenario import parse_scenario

WEDGE = ROOT / "scenarios" / "formation-wedge.toml"
RECEIVER_ROW = {"agents": [3], "period": 5, "steps": [1, 2]}
LINK_ROW = {"scope": "link", "links": [[0, 1], [5, 4]], "period": 4, "steps": [0, 3]}


def scheduled(extra: dict | None = None) -> testudo.Scenario:
    """formation-wedge with no random attack: one receiver schedule and one of two links."""
    sc = testudo.load_scenario(WEDGE)
    return sc.replace(attack={"probability": 0.0, "schedule": [RECEIVER_ROW, LINK_ROW],
                              **(extra or {})})  # fmt: skip


def expected_drops(sc: testudo.Scenario, k: int) -> set[tuple[int, int]]:
    """The (sender, receiver) edges the two tables drop at step k, from their rows alone."""
    out = set()
    if (k - 0) % 5 in (1, 2):
        out |= {(s, 3) for s, _ in sc.in_neighbours(3)}
    if k % 4 in (0, 3):
        out |= {(0, 1), (5, 4)}
    return out


def test_a_link_schedule_loads_and_its_mistakes_are_one_line():
    sc = scheduled()
    rec, link = sc.attack.schedule
    assert (rec.scope, rec.agents, link.scope, link.links) == (
        "receiver", (3,), "link", ((0, 1), (5, 4)))  # fmt: skip
    assert link.receivers == (1, 4)
    base = testudo.load_scenario(WEDGE)
    bad = [
        ({"agents": [1], "period": 3, "steps": [0], "links": [[0, 1]]}, r"links: needs scope"),
        ({"scope": "link", "agents": [1], "period": 3, "steps": [0]}, r"takes links, not agents"),
        ({"scope": "link", "period": 3, "steps": [0]}, r'scope "link" needs links'),
        ({"scope": "link", "links": [[1, 0]], "period": 3, "steps": [0]}, r"\[1, 0\] is not an"),
        ({"period": 3, "steps": [0]}, r"schedule\[0\].agents: the receivers it attacks are"),
        ({**LINK_ROW, "steps": [0, 1, 2, 3]}, r"a burst of 8 attacked steps exceeds max_burst"),
    ]
    for row, match in bad:
        with pytest.raises(testudo.ScenarioError, match=match):
            base.replace(attack={"schedule": [row]})


def test_the_decision_is_the_pattern_and_a_receiver_switches_its_links_off():
    sc = scheduled()
    model = AttackModel(sc)
    pairs = model.links.pairs
    for k in range(20):
        d = model.decide(k)
        assert set(d.dropped_edges) == expected_drops(sc, k), k
        for e in np.flatnonzero(d.drop):
            assert d.droppers(int(e)) == ["schedule"]
    model.apply(SwitchModel(model="schedule[1]", on=False, target=4))
    d = model.decide(20)  # 20 % 4 == 0: only 0 -> 1 of the link table now
    assert set(d.dropped_edges) == {(0, 1)} and (5, 4) in pairs
    with pytest.raises(CommandError, match=r"target: schedule\[1\] does not reach agent 2"):
        model.apply(SwitchModel(model="schedule[1]", on=False, target=2))


def test_the_batched_engine_equals_the_reference_loop_with_both_scopes():
    sc = scheduled({"probability": 0.3}).with_overrides(steps=40)
    batch = assert_same_runs(sc, 2)
    assert batch.dropped.any()


def test_a_sweep_cell_is_simulate_of_its_scenario():
    sc = scheduled().with_overrides(steps=80)
    got = testudo.sweep(sc, alpha=[0.0], max_burst=[3], runs=4, modes=["predict"],
                        frame="leader")  # fmt: skip
    ms = simulate(sc, runs=4, frame="leader", engine="batched").ms.mean(axis=0)
    want = noise_floor(ms[: judge(ms, None, "leader")["valid_steps"]])
    assert got.noise_floor["predict"][0, 0] == want
    plain = testudo.sweep(testudo.load_scenario(WEDGE).with_overrides(steps=80), alpha=[0.0],
                          max_burst=[3], runs=4, modes=["predict"], frame="leader")  # fmt: skip
    assert plain.noise_floor["predict"][0, 0] < want  # the schedule's drops cost


def test_a_link_scope_witness_is_written_and_grows_at_rho_low(tmp_path):
    sc = testudo.Scenario.from_arrays(
        A=[[1.2]], B=[[1.0]], C=[[1.0]], Q=[[1e-3]], R=[[1e-3]], leader_x0=[0.0],
        follower_x0=[[1.0], [2.0]], gains=[[[0.6]], [[1.0]]], edges=[[0, 1], [1, 2], [2, 1]],
        attack={"probability": 0.5, "max_burst": 2, "scope": "link"},
    )  # fmt: skip
    path, out = tmp_path / "links.toml", tmp_path / "witness.toml"
    path.write_text(sc.to_toml())
    assert main(["check", "--worst-case", "--write-attack", str(out), str(path)]) == 0
    wc = worst_case(sc)
    assert wc.witness.scope == "link" and wc.witness.attacked
    written = testudo.load_scenario(out)
    links = {q for s in written.attack.schedule for q in s.links}
    assert links == {tuple(u) for u, _ in wc.witness.attacked}
    assert all(s.scope == "link" for s in written.attack.schedule)
    assert witness_rate(written, wc.witness.period) == pytest.approx(wc.rho_low, rel=0.01)


@pytest.mark.zenoh
def test_the_dashboard_switches_a_schedule_live(net):  # noqa: F811 - the fixture
    _ep, dash, feed = net
    sc = parse_scenario(scheduled().to_toml(), "scheduled.toml")
    attack = Commands(feed, names.attack_control("sch"))
    with DashboardApp(sc, "sch", dash, port=0) as app:
        mc = app.model_controls
        assert {"schedule[0]", "schedule[1]"} <= set(mc.switch)
        assert mc.switch["schedule[1]"].label == model_label("schedule[1]")
        mc.switch["schedule[1]"].value = False
        assert attack.take(1) == [{"op": "model", "model": "schedule[1]", "on": False}]
    attack.sub.undeclare()
    model = AttackModel(sc)  # the command the proxy takes: the links' drops stop
    model.apply(SwitchModel(model="schedule[1]", on=False))
    assert not any(q in {(0, 1), (5, 4)} for k in range(8) for q in model.decide(k).dropped_edges)


@pytest.mark.zenoh
def test_a_real_time_run_drops_exactly_the_schedule_and_replays_bit_for_bit(tmp_path):
    path = tmp_path / "scheduled.toml"
    path.write_text(scheduled().to_toml())
    proc, run_id = start(tmp_path, path, "--realtime", "--speed", "5", steps=60)
    done(proc, run_id)
    rec, _ = checked(tmp_path, path)  # the timing model holds and run_realtime is exact
    sc = rec.scenario
    fates = fates_of(rec)[0]
    dropped = {(f.step, f.sender, f.receiver) for f in fates if f.fate == "dropped"}
    sent = {(f.step, f.sender, f.receiver) for f in fates}  # a stalled sender sent none
    want = {(k, s, r) for k in range(rec.steps) for s, r in expected_drops(sc, k)}
    assert dropped == want & sent
    assert len(dropped) > len(want) / 2
    replay = simulate(path, fates=tmp_path / "run" / "run.mcap")  # `simulate --fates`
    assert replay.figures["fates_replay"] == "the record's states, bit for bit"


@pytest.mark.zenoh
def test_a_lockstep_run_over_processes_equals_simulate_with_both_scopes(tmp_path):
    path = tmp_path / "scheduled.toml"
    path.write_text(scheduled().to_toml())
    sc = testudo.load_scenario(path).with_overrides(steps=30)
    proc = launch(path, tmp_path / "run", "eqsched", "--steps", "30")
    out = finish(proc)
    assert proc.returncode == 0, out
    msgs = read_mcap(tmp_path / "run" / "run.mcap")
    assert_same_states(states(msgs), reference(sc, tmp_path))
    attacked = [m["attacked"] for m in msgs[("proxy", "step")]]
    assert attacked[:4] == [[1, 4], [3], [3], [1, 4]]  # k = 0, 3: the links; 1, 2: receiver 3
    assert leftovers("eqsched") == []


def test_the_report_says_what_each_schedule_dropped(tmp_path):
    sc = scheduled().with_overrides(steps=40)
    record = tmp_path / "run.mcap"
    simulate(sc, record=record)
    m = testudo.analyze(record, report=tmp_path / "report.html").to_dict()
    rows = {r["name"]: r for r in m["attack_models"]}
    into3 = len(sc.in_neighbours(3))
    rec, link = rows["schedule[0]"], rows["schedule[1]"]
    assert (rec["scheduled_steps"], rec["packets_scheduled"]) == (16, 16 * into3)  # k % 5 in 1, 2
    assert (link["scheduled_steps"], link["packets_scheduled"]) == (20, 40)  # k % 4 in 0, 3
    assert rec["as_scheduled"] and link["as_scheduled"]
    assert rec["packets_dropped"] == rec["packets_scheduled"]
    assert (link["units"], link["longest_burst"], link["max_burst"]) == ([[0, 1], [5, 4]], 2, 3)
    assert rec["rms_growth_second_half"] is not None
    page = (tmp_path / "report.html").read_text()
    assert "<h2>Attack models</h2>" in page and "link [[0, 1], [5, 4]] at steps [0, 3]" in page
