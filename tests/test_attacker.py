"""Bring your own attacker (testudo.model.attacker, testudo.agents.plugin_attack): the scenario
key checked at load, the budget enforced outside the plug-in, the shipped examples, and the
drivers that host it bit for bit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import testudo
from testudo.agents.batched import simulate_batch, users_code
from testudo.agents.dos import AttackModel
from testudo.agents.plugin_attack import restart_problem
from testudo.agents.plugin_sight import HISTORY, RealtimeSight
from testudo.agents.realtime import run_realtime
from testudo.agents.simulate import run_once
from testudo.agents.timing_record import RecordedTiming
from testudo.analysis.reader import read_run
from testudo.analysis.timing import fates_of
from testudo.dashboard.replay import ReplayApp
from testudo.frontend import cli
from testudo.model.errors import AttackerError, CommandError, RunFileError, ScenarioError
from testudo.model.messages import AttackerSight, State, SwitchModel, TuneModel
from testudo.model.scenario import load_scenario
from testudo.network.role import scenario_from_reply, scenario_reply
from testudo.network.simulated import record_realtime, record_run

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
WEDGE = SCENARIOS / "formation-wedge.toml"
STEPS = 80  # enough for bursts to reach the bound several times
SIGHT_SEED = 7  # the true states shown to a plug-in in the sight test


def wedge_with(tmp_path: Path, plugin: str, code: str | None = None, *, name: str = "s") -> Path:
    """formation-wedge with its [attack] replaced by `plugin` (TOML), and `code` as a.py."""
    text = WEDGE.read_text()
    head, _, tail = text.partition("[attack]")
    tail = tail[tail.index("[view]") :]
    if code is not None:
        (tmp_path / "a.py").write_text(code)
    path = tmp_path / f"{name}.toml"
    path.write_text(f"{head}[attack]\nmax_burst = 3\n\n{plugin}\n{tail}")
    return path


ALWAYS = """
import numpy as np
from testudo import AttackAction, Attacker


class Always(Attacker):
    def __init__(self, ctx, *, every: int = 1):
        super().__init__(ctx)
        self.every = every

    def decide(self, view):
        return AttackAction(np.full(len(self.ctx.units), view.step % self.every == 0))
"""


# --- validation at load ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("plugin", "code", "match"),
    [
        (
            'attacker = "nowhere.py:X"',
            None,
            r"s\.toml: attack\.plugin\[0\]\.attacker: no such file",
        ),
        (
            'attacker = "a.py:Missing"',
            ALWAYS,
            r"attack\.plugin\[0\]\.attacker: a\.py has no class Missing",
        ),
        (
            'attacker = "a.py:C"',
            "class C:\n    def __init__(self, ctx):\n        pass\n",
            r"attack\.plugin\[0\]\.attacker: C has no decide\(view\) method",
        ),
        (
            'attacker = "a.py:Always"\nsees = "everything"',
            ALWAYS,
            r"attack\.plugin\[0\]\.sees: 'everything' is not one of nothing, packets, truth",
        ),
        (
            'attacker = "a.py:Always"\n[attack.plugin.params]\nq = 1',
            ALWAYS,
            r"attack\.plugin\[0\]\.params\.q: Always\(\) has no parameter 'q'",
        ),
        (
            'attacker = "a.py:Always"\n[attack.plugin.params]\nevery = "big"',
            ALWAYS,
            r"attack\.plugin\[0\]\.params\.every: Always\(\) wants int, got 'big'",
        ),
        (
            'attacker = "a.py:Always"\ntargets = [9]',
            ALWAYS,
            r"attack\.plugin\[0\]\.targets: 9 is not a follower id",
        ),
        (
            'attacker = "a.py:Always"\nname = "bernoulli"',
            ALWAYS,
            r"attack\.plugin\[0\]\.name: 'bernoulli' is taken",
        ),
    ],
)
def test_a_bad_plugin_is_one_line_naming_the_file_and_the_key(
    tmp_path, capsys, plugin, code, match
):
    path = wedge_with(tmp_path, f"[[attack.plugin]]\n{plugin}", code)
    with pytest.raises(ScenarioError, match=match):
        load_scenario(path)
    assert cli.main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "attack.plugin[0]" in err[0], err
    assert "Traceback" not in err[0]


def test_max_burst_defaults_to_the_attack_tables_and_the_budget_is_kept(tmp_path):
    sc = load_scenario(wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Always"', ALWAYS))
    (p,) = sc.attack.plugin
    assert (p.max_burst, p.kappa, p.T, p.sees, p.reach.units) == (3, None, None, "nothing",
                                                                  (1, 2, 3, 4, 5, 6))  # fmt: skip
    table = ('[[attack.plugin]]\nattacker = "a.py:Always"\nmax_burst = 2\n'
             'budget = {kappa = 1, T = 4.0}\nscope = "link"\nlinks = [[2, 1]]')  # fmt: skip
    sc2 = load_scenario(wedge_with(tmp_path, table, ALWAYS, name="t"))
    (q,) = sc2.attack.plugin
    assert (q.max_burst, q.kappa, q.T, q.reach.units) == (2, 1, 4.0, ((2, 1),))


# --- the budget, outside the plug-in ------------------------------------------------------------


def bursts(attacked: np.ndarray) -> list[int]:
    """Every run of consecutive True in a [step] array."""
    out, run = [], 0
    for a in [*attacked.tolist(), False]:
        if a:
            run += 1
        elif run:
            out, run = [*out, run], 0
    return out


def test_a_plugin_that_drops_every_step_is_clipped_to_max_burst(tmp_path):
    path = wedge_with(tmp_path, '[[attack.plugin]]\nname = "always"\nattacker = "a.py:Always"\n'
                      "max_burst = 2", ALWAYS)  # fmt: skip
    sc = load_scenario(path).with_overrides(steps=STEPS)
    record_run(sc, tmp_path / "r.mcap")
    data = read_run(tmp_path / "r.mcap")
    # asked every step, done two of every three: the third is clipped, by the record
    for r in range(1, 7):
        hit = np.zeros(STEPS, dtype=bool)
        clip = np.zeros(STEPS, dtype=bool)
        hit[[k for k, u in data.model_hits["always"] if u == (r,)]] = True
        clip[[k for k, u in data.model_clipped["always"] if u == (r,)]] = True
        assert (hit | clip).all() and not (hit & clip).any()
        assert hit.tolist() == [k % 3 != 2 for k in range(STEPS)]
        assert max(bursts(hit)) == 2 and clip.sum() == STEPS // 3
        assert max(bursts(data.attacked[:, r])) <= 2


def test_the_duration_budget_holds_in_every_window(tmp_path):
    kappa, T = 2.0, 3.0
    path = wedge_with(tmp_path, '[[attack.plugin]]\nname = "always"\nattacker = "a.py:Always"\n'
                      f"max_burst = 10\nbudget = {{kappa = {kappa}, T = {T}}}", ALWAYS)  # fmt: skip
    sc = load_scenario(path).with_overrides(steps=STEPS)
    tr = run_once(sc)
    a = tr.attacked[:, 1].astype(int)
    c = np.concatenate([[0], np.cumsum(a)])
    worst = max(
        c[t] - c[s] - (kappa + (t - s) / T) for s in range(STEPS) for t in range(s + 1, STEPS + 1)
    )
    assert worst <= 1e-9
    assert a.sum() >= STEPS / T, "the greedy ask should spend the long-run budget"


# --- the shipped examples -------------------------------------------------------------------


def test_bernoulli_again_equals_the_built_in_bernoulli_dos_bit_for_bit():
    builtin, plugin = load_scenario("formation-wedge"), load_scenario("wedge-attacker-bernoulli")
    a, b = run_once(builtin), run_once(plugin)
    for field in ("x", "z", "x_hat", "u", "attacked", "sent", "dropped"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert 0.2 < a.attacked[:, 1:].mean() < 0.3  # the bound d = 3 lowers alpha = 0.3
    # and the framework did clip: an ask after three attacked steps in a row
    model = AttackModel(plugin)
    clipped = sum(len(model.decide(k).clipped.get("bernoulli-again", [])) for k in range(300))
    assert clipped > 0


def test_bernoulli_again_under_the_simulate_api_and_its_notice(capsys):
    got = testudo.simulate("wedge-attacker-bernoulli", engine="batched", runs=1)
    want = testudo.simulate("formation-wedge", engine="reference", runs=1)
    np.testing.assert_array_equal(got.ms, want.ms)
    np.testing.assert_array_equal(got.attack_share, want.attack_share)
    assert cli.main(["simulate", "wedge-attacker-bernoulli", "--runs", "2"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "testudo: attacker BernoulliAgain (attackers.py:BernoulliAgain): per-agent reference "
        "loop, absolute frame; the batched engine runs only the built-in attack models and "
        "plug-ins with decide_batch, the leader frame only the built-in ones"
    ]


def test_innovation_jammer_drops_when_the_estimate_moved_most():
    sc = load_scenario("wedge-attacker-jammer").with_overrides(steps=STEPS)
    rec = []
    run_once(sc, on_step=rec.append)
    given: dict[tuple[int, int], np.ndarray] = {}
    threshold = dict(sc.attack.plugin[0].spec.params)["threshold"]
    asked_any = 0
    for r in rec:
        k, packets = r.step, r.packets
        for i in range(1, 7):
            senders = [s for s, _ in sc.in_neighbours(i)]
            moved = [np.linalg.norm(np.array(packets[s].x_hat) - given[(s, i)])
                     for s in senders if (s, i) in given]  # fmt: skip
            asks = bool(moved) and max(moved) > threshold
            asked_any += asks
            hit = [i] in r.decision.hits.get("jammer", [])
            clip = [i] in r.decision.clipped.get("jammer", [])
            assert asks == (hit or clip), (k, i)
            if not hit:
                for s in senders:
                    given[(s, i)] = np.array(packets[s].x_hat)
    assert asked_any > 10


def test_leader_cut_spends_its_budget_on_the_leaders_links():
    sc = load_scenario("wedge-attacker-leadercut").with_overrides(steps=STEPS)
    (p,) = sc.attack.plugin
    model = AttackModel(sc)
    hits = [model.decide(k).hits.get("leader-cut", []) for k in range(STEPS)]
    done = np.array([[list(u) in h for u in p.reach.units] for h in hits])
    # greedy within d = 4 and kappa + t / T: 4 steps, then every other one
    assert done[:, 0].tolist() == [True] * 4 + [k % 2 == 1 for k in range(4, STEPS)]
    for u in range(2):
        a = done[:, u].astype(int)
        c = np.concatenate([[0], np.cumsum(a)])
        assert all(c[t] - c[s] <= p.kappa + (t - s) / p.T + 1e-9
                   for s in range(STEPS) for t in range(s + 1, STEPS + 1))  # fmt: skip
        assert max(bursts(done[:, u])) <= p.max_burst
        assert a.sum() >= STEPS / p.T  # it spends the long-run budget
    tr = run_once(sc)
    assert not tr.attacked[:, [2, 3, 5, 6]].any()  # only 1 and 4 hear the leader


def test_schedule_attacker_replays_its_schedule_and_the_fourth_step_is_clipped():
    sc = load_scenario("wedge-attacker-schedule").with_overrides(steps=120)
    tr = run_once(sc)
    want = np.zeros((120, 7), dtype=bool)
    for k in (20, 21, 22, 60, 61, 62):
        want[k, [1, 4]] = True
    want[[100, 101, 102], 1] = True
    np.testing.assert_array_equal(tr.attacked, want)
    model = AttackModel(sc)
    clipped = {k: model.decide(k).clipped for k in range(120)}
    assert {k: c for k, c in clipped.items() if c} == {103: {"witness": [[1]]}}


# --- on the record, over the network, and when it fails -------------------------------------------


def test_the_plugins_source_is_on_the_record_hashed_and_read_back(tmp_path):
    sc = load_scenario("wedge-attacker-jammer").with_overrides(steps=20)
    record_run(sc, tmp_path / "r.mcap")
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        att = {a.name: a.data for a in reader.iter_attachments()}
    m = meta["attacker/jammer"]
    source = (SCENARIOS / "attackers.py").read_bytes()
    assert att == {"attacker/jammer/attackers.py": source}
    assert m["sha256"] == hashlib.sha256(source).hexdigest() and m["sees"] == "packets"
    assert json.loads(m["params"]) == {"threshold": 0.15} and m["class"] == "InnovationJammer"
    # the record alone is enough: the folder it came from is not needed
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (tmp_path / "r.mcap").rename(moved / "r.mcap")
    data = read_run(moved / "r.mcap")
    assert data.scenario.attack.plugin[0].spec.source == source.decode()


def test_an_external_proxy_gets_the_plugins_source_from_the_hub(tmp_path):
    code = ALWAYS.replace("view.step % self.every == 0", "view.step % self.every == 1")
    path = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Always"', code)
    sc = load_scenario(path)
    reply = scenario_reply(sc)
    (tmp_path / "a.py").unlink()  # as on another host
    got = scenario_from_reply(reply)
    assert got.attack.plugin[0].spec.source == code
    assert got.attack.plugin[0].spec.cls.__name__ == "Always"


def test_a_plugin_that_fails_mid_run_stops_the_run_in_one_line(tmp_path, capsys):
    code = ALWAYS + (
        "\n\nclass Bad(Always):\n    def decide(self, view):\n"
        "        if view.step == 12:\n            raise RuntimeError('boom')\n"
        "        return super().decide(view)\n\n\n"
        "class Wrong(Always):\n    def decide(self, view):\n"
        "        return AttackAction(np.zeros(2, dtype=bool))\n"
    )
    bad = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Bad"', code)
    with pytest.raises(AttackerError, match=r"^Bad \(plugin\[0\]\): step 12: decide\(\) raised "
                       r"RuntimeError: boom$"):  # fmt: skip
        run_once(load_scenario(bad))
    wrong = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Wrong"', None, name="w")
    with pytest.raises(AttackerError, match=r"step 0: decide\(\) returned drop of shape \(2,\)"):
        run_once(load_scenario(wrong))
    out = tmp_path / "rec.mcap"
    assert cli.main(["simulate", str(bad), "--record", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    said = "testudo: error: Bad (plugin[0]): step 12: decide() raised RuntimeError: boom"
    assert err[1:] == [said]
    assert err[0].startswith("testudo: attacker Bad (a.py:Bad): per-agent reference loop")
    data = read_run(out)
    assert data.steps == 12  # steps 0..11, every one recorded


BEHIND = """
import numpy as np
from testudo import AttackAction


class Behind:
    def __init__(self, ctx, *, gap: float = 2.0):
        self.ctx, self.gap = ctx, gap

    def decide(self, view):
        x = view.truth
        return AttackAction(np.array([x[0, 0] - x[u, 0] > self.gap for u in self.ctx.units]))
"""


def test_truth_is_an_omniscient_bound_refused_by_the_proxy(tmp_path):
    table = '[[attack.plugin]]\nattacker = "a.py:Behind"\nsees = "truth"\nmax_burst = 1000'
    path = wedge_with(tmp_path, table, BEHIND)
    sc = load_scenario(path).with_overrides(steps=STEPS)
    assert sc.attack.plugin[0].omniscient
    tr = run_once(sc)  # it drops a follower exactly while it truly lags the leader by > 2
    want = tr.x[:, :1, 0] - tr.x[:, 1:, 0] > 2.0
    np.testing.assert_array_equal(tr.attacked[:, 1:], want)
    assert want.any() and not want.all()
    assert cli.main(["run", str(path), "--steps", "5", "--no-dashboard", "--out",
                     str(tmp_path / "run")]) == 2  # fmt: skip
    # marked in check, analyze and the report
    (fig,) = testudo.check(sc).figures["attackers"]
    assert fig["omniscient"] is True and fig["sees"] == "truth"
    record_run(sc, tmp_path / "t.mcap")
    res = testudo.analyze(tmp_path / "t.mcap", report=tmp_path / "report.html")
    (line,) = res.figures["attackers"]
    assert "OMNISCIENT BOUND: it sees the true states" in line
    (row,) = [r for r in res.figures["attack_models"] if r["kind"] == "plugin"]
    assert row["omniscient"] is True and row["burst_bound_held"] is True
    assert "OMNISCIENT BOUND" in (tmp_path / "report.html").read_text()


# --- live commands --------------------------------------------------------------------------


def test_a_live_switch_and_tune_reach_the_plugin_without_shifting_its_draws():
    sc = load_scenario("wedge-attacker-bernoulli").with_overrides(steps=60)
    ref, live = AttackModel(sc), AttackModel(sc)
    off = range(20, 30)
    for k in range(60):
        if k == 20:
            live.apply(SwitchModel("bernoulli-again", False))
        if k == 30:
            live.apply(SwitchModel("bernoulli-again", True))
        a, b = ref.decide(k), live.decide(k)
        if k in off:
            assert b.attacked == () and b.hits["bernoulli-again"] == []
        elif k >= 34:  # the burst counters agree again after d + 1 steps
            assert a.attacked == b.attacked, k
    live.apply(TuneModel("bernoulli-again", {"probability": 1.0}))
    assert live.plugins.hosted[0].attacker.probability == 1.0
    with pytest.raises(CommandError, match=r"^q: not a live parameter of bernoulli-again"):
        live.apply(TuneModel("bernoulli-again", {"q": 1.0}))
    with pytest.raises(CommandError, match=r"^target: model witness does not reach agent 2$"):
        AttackModel(load_scenario("wedge-attacker-schedule")).apply(
            SwitchModel("witness", False, 2)
        )


INJECT = """
import numpy as np
from testudo import AttackAction


class Push:
    deception = True

    def __init__(self, ctx, *, by: float = 0.5):
        self.ctx, self.by = ctx, by

    def decide(self, view):
        inject = np.zeros((len(self.ctx.units), self.ctx.n))
        inject[:, 0] = self.by if view.step % 3 == 0 else 0.0
        return AttackAction(np.zeros(len(self.ctx.units), dtype=bool), inject)


class Sneaky(Push):
    deception = False
"""


def test_a_deception_plugin_adds_its_injection_and_the_record_has_the_truth(tmp_path):
    path = wedge_with(tmp_path, '[[attack.plugin]]\nname = "push"\nattacker = "a.py:Push"\n'
                      "targets = [3]", INJECT)  # fmt: skip
    sc = load_scenario(path).with_overrides(steps=12)
    rec = []
    run_once(sc, on_step=rec.append)
    for r in rec:
        (box,) = [b for b in r.inboxes if b.receiver == 3]
        (got,) = box.delivered  # 3 hears 2 only
        sent = np.array(r.packets[2].x_hat)
        want = sent + (np.array([0.5, 0, 0, 0]) if r.step % 3 == 0 else 0.0)
        np.testing.assert_array_equal(np.array(got.x_hat), want)
        assert [(d.sender, d.attacks) for d in box.deceived] == (
            [(2, ["push"])] if r.step % 3 == 0 else []
        )
    sneaky = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Sneaky"', None, name="n")
    with pytest.raises(AttackerError, match=r"step 0: decide\(\) injected, but the class has no "
                       r"deception = True"):  # fmt: skip
        run_once(load_scenario(sneaky))


def test_replay_and_compare_take_a_plugins_record_without_its_folder(tmp_path, capsys):
    sc = load_scenario("wedge-attacker-leadercut").with_overrides(steps=30)
    (tmp_path / "a").mkdir()
    record_run(sc, tmp_path / "a" / "run.mcap")
    run = read_run(tmp_path / "a" / "run.mcap")
    with ReplayApp([run], port=0) as app:
        app.step.value = 2  # LeaderCut's third step: 0 -> 1 and 0 -> 4 dropped
        assert app.wait_drawn(app.version, 10.0)
        assert "dropped 0→1" in app.status.content and "0→4" in app.status.content
    capsys.readouterr()  # what the replay printed
    assert cli.main(["compare", str(tmp_path / "a" / "run.mcap"), "formation-wedge", "--steps",
                     "30", "--json"]) == 0  # fmt: skip
    got = json.loads(capsys.readouterr().out)
    assert [r["scenario"] for r in got["runs"]] == ["wedge-attacker-leadercut", "formation-wedge"]
    assert got["runs"][0]["attackers"][0].startswith("attacker leader-cut: LeaderCut")


def test_a_sweep_over_d_moves_the_bound_of_a_plugin_that_leaves_it_to_the_attack(tmp_path):
    table = '[[attack.plugin]]\nname = "always"\nattacker = "a.py:Always"'
    sc = load_scenario(wedge_with(tmp_path, table, ALWAYS)).with_overrides(steps=60)
    got = testudo.sweep(sc, alpha=[0.0], max_burst=[1, 2], runs=1, modes=["predict"])
    floors = got.figures["modes"]["predict"]["noise_floor"][0]
    for j, d in enumerate((1, 2)):  # the cell's d is the plug-in's: its floor is that run's
        cell = sc.replace(attack={"max_burst": d})
        assert cell.attack.plugin[0].max_burst == d
        want = testudo.simulate(cell, runs=1).noise_floor
        assert floors[j] == pytest.approx(want, rel=1e-12)
    assert floors[0] != floors[1]


SPY = """
import numpy as np
from testudo import AttackAction


class Spy:
    log = []  # what each step showed it (the test reads the class's list)

    def __init__(self, ctx):
        self.ctx = ctx

    def decide(self, view):
        got = {j: p.x_hat.copy() for j, p in view.packets.items()}
        Spy.log.append((view.step, got, view.truth.copy(), view.truth_step.copy()))
        return AttackAction(np.array([view.step % 2 == 0 and bool(got)] * len(self.ctx.units)))
"""


def test_in_virtual_real_time_a_plugin_sees_every_packet_and_the_true_state_of_its_step(tmp_path):
    """`simulate --realtime` has no order of arrival: as in lockstep, every packet of step k
    and x(k). Behind drops a follower exactly while it truly lags the leader by more than 2."""
    table = '[[attack.plugin]]\nattacker = "a.py:Behind"\nsees = "truth"\nmax_burst = 1000'
    sc = load_scenario(wedge_with(tmp_path, table, BEHIND)).with_overrides(steps=STEPS)
    tr = run_realtime(sc.as_realtime())
    want = tr.x[:, :1, 0] - tr.x[:, 1:, 0] > 2.0
    np.testing.assert_array_equal(tr.attacked[:, 1:], want)
    assert want.any() and not want.all()
    jam = testudo.simulate("wedge-attacker-jammer", realtime=True, steps=STEPS)
    assert jam.attack_share[0] > 0


def test_fates_show_a_plugin_what_the_record_says_it_saw(tmp_path):
    """A real-time record's AttackerSight of step k: the plug-in is shown those senders'
    packets of step k (as the replayed run sent them) and the true states of the steps it
    names; a record without a step's sight is refused."""
    table = '[[attack.plugin]]\nattacker = "a.py:Spy"\nsees = "truth"\nmax_burst = 2'
    sc = load_scenario(wedge_with(tmp_path, table, SPY)).with_overrides(steps=30).as_realtime()
    spy = sc.attack.plugin[0].spec.cls
    rec = tmp_path / "virtual.mcap"
    record_realtime(sc, rec)
    run = read_run(rec)
    fates, steps = fates_of(run)
    agents = len(sc.agents)
    sights = [AttackerSight(k, [k % agents] if k % 3 else [],
                            [max(-1, k - 1 - i % 2) for i in range(agents)])
              for k in range(30)]  # fmt: skip
    spy.log.clear()
    tr = run_realtime(sc, RecordedTiming(fates, steps, 30, sights=sights))
    assert [e[0] for e in spy.log] == list(range(30))
    heard = {j for i in sc.agent_ids[1:] for j, _ in sc.in_neighbours(i)}  # Spy's links
    assert 0 < len(heard) < agents
    for (k, got, x, at), s in zip(spy.log, sights, strict=True):
        assert sorted(got) == [j for j in s.senders if j in heard]
        for j, x_hat in got.items():
            np.testing.assert_array_equal(x_hat, tr.x_hat[k, j])
        np.testing.assert_array_equal(at, s.truth)
        for i, t in enumerate(s.truth):
            if t < 0:
                assert np.isnan(x[i]).all()
            else:
                np.testing.assert_array_equal(x[i], tr.x[t, i])
    dropped = tr.attacked[:, 1:].any(axis=1)
    want = np.array([k % 2 == 0 and k % 3 != 0 and k % agents in heard for k in range(30)])
    np.testing.assert_array_equal(dropped, want)  # asked, and d = 2 never binds here
    with pytest.raises(RunFileError, match="fates: the record has no attacker sight of step 4"):
        run_realtime(sc, RecordedTiming(fates, steps, 30, sights=sights[:4]))


def test_a_restarted_proxy_refuses_a_plugin_that_saw_in_one_line():
    jam = load_scenario("wedge-attacker-jammer")
    assert restart_problem(jam, 0) is None
    assert restart_problem(load_scenario("wedge-attacker-leadercut"), 40) is None
    assert restart_problem(jam, 40) == (
        f'{jam.path}: attack.plugin[0].sees: "packets": a proxy restarted at step 40 cannot '
        "rebuild InnovationJammer's state (it saw the packets of the steps before, which the "
        "new proxy never had); the run cannot go on exactly"
    )


# --- decide_batch: the batched engine ---------------------------------------------------------

BATCHED = """
import numpy as np
from testudo import AttackAction


class Coin:  # the paper's DoS, as BernoulliAgain, with a vectorised decide_batch
    def __init__(self, ctx, *, probability: float = 0.3):
        self.ctx, self.probability = ctx, probability

    def decide(self, view):
        return AttackAction(np.array([g.random() for g in self.ctx.bernoulli]) < self.probability)

    @classmethod
    def decide_batch(cls, attackers, views):
        u = np.array([[g.random() for g in a.ctx.bernoulli] for a in attackers])
        return [AttackAction(row) for row in u < attackers[0].probability]


class Peek(Coin):  # sees the packets: drops a receiver while its sender 0 estimate is right of 2
    def decide(self, view):
        p = view.packets.get(0)
        return AttackAction(np.full(len(self.ctx.units), p is not None and p.x_hat[0] > 2.0))

    @classmethod
    def decide_batch(cls, attackers, views):
        return [a.decide(v) for a, v in zip(attackers, views)]


class Short(Coin):
    @classmethod
    def decide_batch(cls, attackers, views):
        return [AttackAction(np.zeros(len(attackers[0].ctx.units), dtype=bool))]
"""


def _like_the_loop(sc, runs: int) -> None:
    """The batched engine's runs, run by run, against the per-agent loop's: the same attacks,
    the states to rounding (the engine sums in another order: not bit for bit, plug-in or not)."""
    got = simulate_batch(sc, runs, first_run=2, trajectories=True)
    for r in range(runs):
        want = run_once(sc, run=2 + r)
        np.testing.assert_array_equal(got.attacked[r], want.attacked)
        for name in ("x", "z", "x_hat", "u"):
            np.testing.assert_allclose(getattr(got, name)[r], getattr(want, name), rtol=1e-9,
                                       atol=1e-12, err_msg=name)  # fmt: skip


LOOPED = """
from testudo.scenarios.attackers import LeaderCut, ScheduleAttacker


def looped(attackers, views):
    return [a.decide(v) for a, v in zip(attackers, views)]


class LoopCut(LeaderCut):
    decide_batch = staticmethod(looped)


class LoopSchedule(ScheduleAttacker):
    decide_batch = staticmethod(looped)
"""


@pytest.mark.parametrize(
    ("name", "cls", "loop"),
    [("wedge-attacker-leadercut", "LeaderCut", "LoopCut"),
     ("wedge-attacker-schedule", "ScheduleAttacker", "LoopSchedule")],
)  # fmt: skip
def test_decide_batch_of_the_shipped_examples_equals_decide_per_run(tmp_path, name, cls, loop):
    """Their vectorised decide_batch against decide run by run, in the batched engine: bit for
    bit; and the batched engine against the per-agent loop."""
    path = SCENARIOS / f"{name}.toml"
    sc = load_scenario(path).with_overrides(steps=STEPS)
    assert not users_code(sc)  # no notice: the batched engine hosts them
    (tmp_path / "a.py").write_text(LOOPED)
    text = path.read_text().replace(f'"attackers.py:{cls}"', f'"a.py:{loop}"')
    (tmp_path / "s.toml").write_text(text)
    looped = load_scenario(tmp_path / "s.toml").with_overrides(steps=STEPS)
    assert looped.attack.plugin[0].spec.name == loop
    got = simulate_batch(sc, 3, trajectories=True)
    want = simulate_batch(looped, 3, trajectories=True)
    for field in ("x", "z", "x_hat", "u", "attacked"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), field)
    assert got.attacked.any() and not got.attacked.all()
    _like_the_loop(sc, 2)


def test_a_vectorised_bernoulli_equals_the_built_in_dos_in_the_batched_engine(tmp_path):
    coin = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Coin"', BATCHED)
    sc = load_scenario(coin).with_overrides(steps=STEPS)
    _like_the_loop(sc, 2)
    built_in = load_scenario(WEDGE).with_overrides(steps=STEPS)
    got = simulate_batch(sc, 4, trajectories=True)
    want = simulate_batch(built_in, 4, trajectories=True)
    for name in ("x", "z", "x_hat", "u", "attacked"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)
    assert want.attacked.any()
    peek = load_scenario(
        wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Peek"\nsees = "packets"',
                   name="peek")
    ).with_overrides(steps=STEPS)  # fmt: skip
    _like_the_loop(peek, 2)
    assert simulate_batch(peek, 2, trajectories=True).attacked.any()


def test_a_bad_decide_batch_is_one_line_and_no_decide_batch_falls_back(tmp_path, capsys):
    short = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "a.py:Short"', BATCHED)
    with pytest.raises(AttackerError, match=r"^Short \(plugin\[0\]\): step 0: decide_batch\(\) "
                       r"returned 1 actions for 3 runs$"):  # fmt: skip
        simulate_batch(load_scenario(short).with_overrides(steps=5), 3)
    (tmp_path / "b.py").write_text(
        "class Own:\n    def __init__(self, ctx):\n        pass\n\n"
        "    def decide(self, view):\n        pass\n\n"
        "    def decide_batch(self, views):\n        pass\n"
    )
    own = wedge_with(tmp_path, '[[attack.plugin]]\nattacker = "b.py:Own"', name="own")
    with pytest.raises(ScenarioError, match=r"own\.toml: attack\.plugin\[0\]\.attacker: "
                       r"Own\.decide_batch must be a staticmethod or classmethod taking "
                       r"\(attackers, views\)$"):  # fmt: skip
        load_scenario(own)
    jam = load_scenario("wedge-attacker-jammer")
    assert users_code(jam)  # InnovationJammer has no decide_batch: the per-agent loop
    with pytest.raises(ScenarioError, match="hosts only plug-in attackers with decide_batch"):
        simulate_batch(jam, 2)


def test_a_step_decided_late_is_shown_the_newest_states_of_steps_up_to_its_own(tmp_path):
    """The real-time proxy decides step k late (a loaded machine) after states of later steps
    came: it shows each agent's newest state of a step s <= k, never a later one, and NaN and
    -1 where it kept none (RealtimeSight, HISTORY states per agent)."""
    table = '[[attack.plugin]]\nattacker = "a.py:Spy"\nsees = "truth"\nmax_burst = 2'
    sc = load_scenario(wedge_with(tmp_path, table, SPY)).as_realtime()
    sight = RealtimeSight(sc)
    n, agents = sc.dynamics.n, len(sc.agent_ids)
    rng = np.random.default_rng(SIGHT_SEED)
    x = rng.normal(size=(HISTORY + 10, agents, n))

    def state(k: int, i: int) -> State:
        return State(k, i, x[k, i].tolist(), [], [], [])

    for k in range(HISTORY + 10):  # agent 0 runs 3 steps ahead of the others
        sight.states([state(k, 0)])
        if k >= 3:
            sight.states([state(k - 3, i) for i in range(1, agents)])
    sight.states([state(2, 0)])  # an older one: ignored
    _, truth, record = sight.view(HISTORY + 5, {})
    want = [HISTORY + 5] * agents  # agent 0 has 4 later states, the others 1: not shown
    np.testing.assert_array_equal(truth.step, want)
    assert record.truth == want
    for i, s in enumerate(want):
        np.testing.assert_array_equal(truth.x[i], x[s, i])
    _, early, _ = sight.view(9, {})  # agent 0 keeps steps 10.., the others 7..
    assert early.step[0] == -1 and np.isnan(early.x[0]).all()
    np.testing.assert_array_equal(early.step[1:], 9)
