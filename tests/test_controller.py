"""Bring your own controller (testudo.model.controller): the public API, the validation at load, the
paper's (9) as a user controller equal bit for bit to the built-in, and the run-time errors."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from conftest import ROOT
from mcap.reader import make_reader

import testudo
from testudo.agents.core import AgentCore
from testudo.agents.noise import controller_seed
from testudo.agents.simulate import run_once
from testudo.agents.sweep import sweep_grid
from testudo.analysis.reader import read_run
from testudo.dashboard.status import theorem1_verdict
from testudo.frontend import cli
from testudo.frontend.commands import compare as compare_cmd
from testudo.model.controller import ControllerSpec, describe
from testudo.model.errors import ControllerError, ScenarioError
from testudo.model.scenario import NO_ATTACK, load_scenario, parse_scenario
from testudo.network.role import scenario_from_reply, scenario_reply
from testudo.network.simulated import record_run

SCENARIOS = ROOT / "scenarios"

SMALL = """
[run]
steps = 12
seed = 3

[dynamics]
A = [[1.2, 0.25], [-0.2, 1.0]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
Q = [[0.01, 0.0], [0.0, 0.01]]
R = [[0.01]]

[leader]
x0 = [1.0, 0.5]
input = 0.8

[[followers]]
x0 = [1.5, 1.0]
gain = [[-0.2, 0.4]]

[[followers]]
x0 = [2.5, 2.0]
gain = [[-0.3, 0.04]]
offset = [0.0, 0.0]

[topology]
edges = [[0, 1], [1, 2, 0.5], [0, 2, 2.0]]

[attack]
windows = [{ agents = [1], start = 5, stop = 8 }]
"""

RECORDING = """
import numpy as np
from testudo import ControllerContext, Observation

SEEN = []
CONTEXTS = []


class Recording:  # no base class: the two methods are the interface
    def __init__(self, ctx: ControllerContext, *, k: float = 1.0) -> None:
        self.ctx, self.k = ctx, k
        CONTEXTS.append(ctx)

    def control(self, obs: Observation) -> np.ndarray:
        SEEN.append((self.ctx.agent, obs))
        return self.k * np.zeros(self.ctx.m) + obs.leader_input
"""


def with_controller(text: str, ref: str, params: dict | None = None) -> str:
    """`text` with [protocol] controller = ref (and [protocol.params])."""
    doc = tomlkit.parse(text)
    protocol = doc.setdefault("protocol", tomlkit.table())
    protocol["controller"] = ref
    if params is not None:
        protocol["params"] = params
    return tomlkit.dumps(doc)


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


def assert_same_run(a, b) -> None:
    for field in ("x", "z", "x_hat", "u", "attacked"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_the_public_api_is_re_exported_and_frozen():
    for name in ("Controller", "ControllerContext", "Observation", "NeighbourView"):
        assert getattr(testudo, name).__module__ == "testudo.model.controller"
    sc = load_scenario(SCENARIOS / "wedge-controller-paper.toml")
    core = AgentCore(sc, 3)
    ctx = core.controller.ctx
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.agent = 4  # type: ignore[misc]
    assert ctx.neighbours == ((2, 1.0),) and ctx.agent == 3 and ctx.dt == 0.1
    assert AgentCore(sc, 1).controller.ctx.neighbours == ((0, 1.0), (2, 1.0))  # leader first
    assert ctx.B_bar.shape == (4, 2) and ctx.m == 2 and ctx.n == 4
    assert ctx.seed == controller_seed(7, 0, 3) != controller_seed(7, 0, 2)
    assert AgentCore(sc, 0).controller is None  # the leader keeps its own input


def test_the_paper_protocol_file_equals_the_built_in_bit_for_bit():
    builtin = load_scenario(SCENARIOS / "formation-wedge.toml")
    user = load_scenario(SCENARIOS / "wedge-controller-paper.toml")
    assert builtin.controller is None and isinstance(user.controller, ControllerSpec)
    assert user.controller.name == "PaperProtocol" and user.controller.source_name.endswith(".py")
    assert_same_run(run_once(builtin), run_once(user))


@pytest.mark.parametrize("mode", ["predict", "hold", "none"])
def test_the_paper_protocol_file_equals_the_built_in_under_delays_and_every_mode(mode):
    text = (SCENARIOS / "wedge-hostile-network.toml").read_text()
    text += f'\n[protocol]\ncompensation = "{mode}"\n'
    builtin = parse_scenario(text, str(SCENARIOS / "hostile.toml")).with_overrides(steps=120)
    user = parse_scenario(
        with_controller(text, "paper_protocol.py:PaperProtocol"), str(SCENARIOS / "hostile.toml")
    ).with_overrides(steps=120)
    assert user.attack.delay  # packets arrive late: the ages and predictions are exercised
    assert_same_run(run_once(builtin), run_once(user))


def test_an_importable_module_works_as_well():
    text = with_controller(SMALL, "testudo.scenarios.paper_protocol:PaperProtocol")
    user = parse_scenario(text, "small.toml")
    assert "u_i(k) = G_i" in user.controller.source
    assert_same_run(run_once(parse_scenario(SMALL, "small.toml")), run_once(user))


def test_the_observation_against_an_independent_computation(tmp_path):
    write(tmp_path, "rec.py", RECORDING)
    sc = parse_scenario(with_controller(SMALL, "rec.py:Recording", {"k": 2.0}), str(tmp_path / "s"))
    module = sys.modules[sc.controller.cls.__module__]
    tr = run_once(sc)
    seen = [obs for agent, obs in module.SEEN if agent == 1]
    assert [o.step for o in seen] == list(range(12))
    views = [o.neighbours[0] for o in seen]  # agent 1 hears only the leader
    assert [v.delivered for v in views] == [True] * 5 + [False] * 3 + [True] * 4
    assert [v.age for v in views] == [0] * 5 + [1, 2, 3] + [0] * 4
    assert views[0].id == 0 and views[0].weight == 1.0 and views[0].lost is False
    # x_hat during the blackout: the leader's last estimate (step 4) predicted by (7)
    A = sc.dynamics.A
    B_bar = module.CONTEXTS[0].B_bar
    u0 = sc.leader_input
    x = tr.x_hat[4, 0]
    for k in (5, 6, 7):
        x = A @ x + B_bar @ u0
        np.testing.assert_allclose(views[k].x_hat, x, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(views[8].x_hat, tr.x_hat[8, 0])  # delivered again
    np.testing.assert_array_equal(seen[3].x_hat, tr.x_hat[3, 1])
    with pytest.raises(ValueError, match="read-only"):
        seen[3].x_hat[0] = 1.0
    # agent 2: the leader at weight b_2 = 2.0, then agent 1 at 0.5 (the scenario's order)
    two = next(obs for agent, obs in module.SEEN if agent == 2)
    assert [(v.id, v.weight) for v in two.neighbours] == [(0, 2.0), (1, 0.5)]
    np.testing.assert_array_equal(tr.u[:, 1, :], np.broadcast_to(u0, (12, 1)))


@pytest.mark.parametrize(
    ("ref", "params", "source", "match"),
    [
        ("nowhere.py:X", None, None, r"protocol\.controller: no such file .*nowhere\.py"),
        ("c.py:Missing", None, "class Other: pass\n", r"protocol\.controller: c\.py has no class"),
        ("c.py:C", None, "class C:\n    pass\n", r"protocol\.controller: C has no control"),
        ("c.py", None, "", r"protocol\.controller: expected 'file\.py:Class'"),
        ("c.py:C", None, "raise RuntimeError('nope')\n", r"c\.py fails to load: RuntimeError"),
        ("c.py:C", None, "def broken(:\n", r"c\.py fails to load: SyntaxError"),
        ("no_such_pkg.mod:C", None, None, r"cannot import module 'no_such_pkg\.mod'"),
        ("c.py:C", {"q": 1}, "GOOD", r"protocol\.params\.q: C\(\) has no parameter 'q'"),
        ("c.py:C", {}, "NEEDS", r"protocol\.params: C\(\) needs 'k' \(no default\)"),
        ("c.py:C", {"k": "big"}, "NEEDS", r"protocol\.params\.k: C\(\) wants float, got 'big'"),
        ("c.py:C", None, "NOCTX", r"must take the ControllerContext as its first"),
    ],
)
def test_each_load_failure_is_one_line_naming_the_file_and_key(
    tmp_path, ref, params, source, match, capsys
):
    bodies = {
        "GOOD": "class C:\n    def __init__(self, ctx):\n        pass\n"
        "    def control(self, obs):\n        return obs.leader_input\n",
        "NEEDS": "class C:\n    def __init__(self, ctx, *, k: float):\n        pass\n"
        "    def control(self, obs):\n        return obs.leader_input\n",
        "NOCTX": "class C:\n    def __init__(self, *, k=1):\n        pass\n"
        "    def control(self, obs):\n        return obs.leader_input\n",
    }
    if source is not None:
        write(tmp_path, "c.py", bodies.get(source, source))
    path = write(tmp_path, "s.toml", with_controller(SMALL, ref, params))
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(path)
    assert str(err.value).startswith(f"{path}: protocol.") and "\n" not in str(err.value)
    assert cli.main(["simulate", str(path)]) == 2
    out = capsys.readouterr()
    assert out.err.count("\n") == 1 and "Traceback" not in out.err


def test_params_without_a_controller_are_refused():
    with pytest.raises(ScenarioError, match=r"s\.toml: protocol\.params: given without"):
        parse_scenario(SMALL + "\n[protocol.params]\nk = 1\n", "s.toml")


@pytest.mark.parametrize(
    ("body", "match"),
    [
        (
            "raise RuntimeError('boom')",
            r"Bad: agent 2, step 4: control\(\) raised RuntimeError: boom",
        ),
        (
            "return np.zeros(3)",
            r"Bad: agent 2, step 4: control\(\) returned shape \(3,\), expected",
        ),
        ("return np.array([np.nan])", r"Bad: agent 2, step 4: control\(\) returned a non-finite"),
    ],
)
def test_a_failing_controller_stops_its_agent_with_one_line(tmp_path, body, match, capsys):
    write(
        tmp_path,
        "bad.py",
        "import numpy as np\n\nclass Bad:\n    def __init__(self, ctx):\n        self.ctx = ctx\n"
        "    def control(self, obs):\n"
        f"        if self.ctx.agent == 2 and obs.step == 4:\n            {body}\n"
        "        return obs.leader_input\n",
    )
    path = write(tmp_path, "s.toml", with_controller(SMALL, "bad.py:Bad"))
    with pytest.raises(ControllerError, match=match):
        run_once(load_scenario(path))
    assert cli.main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("testudo: error: Bad: agent 2, step 4") and len(err) == 2


def test_the_leader_frame_is_refused_for_a_user_controller():
    sc = load_scenario(SCENARIOS / "wedge-controller-consensus.toml")
    with pytest.raises(ValueError, match="leader frame is exact only for the built-in"):
        run_once(sc, frame="leader")


def test_the_shipped_examples_do_what_they_say():
    steps = 150
    paper = run_once(load_scenario(SCENARIOS / "formation-wedge.toml").with_overrides(steps=steps))
    trig_sc = load_scenario(SCENARIOS / "wedge-controller-triggered.toml").with_overrides(
        steps=steps
    )
    trig = run_once(trig_sc)
    assert np.abs(trig.u[:, 1:]).max() <= 2.0  # saturated at u_max
    held = np.all(trig.u[1:, 1:] == trig.u[:-1, 1:], axis=-1)  # [step, follower]
    assert 0.2 < held.mean() < 1.0  # it holds its input on some steps, not all
    assert not np.array_equal(trig.u, paper.u)
    cons_sc = load_scenario(SCENARIOS / "wedge-controller-consensus.toml").with_overrides(
        steps=steps
    )
    cons = run_once(cons_sc)
    assert not np.array_equal(cons.u, paper.u)
    # with nothing attacked every neighbour is delivered fresh: the renormalisation is 1, and
    # delivered consensus is (9) itself
    calm = dataclasses.replace(cons_sc, attack=NO_ATTACK)
    assert_same_run(run_once(calm), run_once(dataclasses.replace(calm, controller=None)))


def test_the_record_names_the_controller_and_carries_its_source(tmp_path):
    write(tmp_path, "dc.py", (SCENARIOS / "delivered_consensus.py").read_text())
    text = with_controller(SMALL, "dc.py:DeliveredConsensus", {"gain_scale": 0.5})
    sc = load_scenario(write(tmp_path, "s.toml", text))
    tr = record_run(sc, tmp_path / "sim.mcap")
    with open(tmp_path / "sim.mcap", "rb") as f:  # mcap's own reader, not ours
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        files = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
    assert meta["controller"] == {
        "ref": "dc.py:DeliveredConsensus",
        "class": "DeliveredConsensus",
        "params": '{"gain_scale": 0.5}',
        "source": "controller/dc.py",
    }
    assert files["controller/dc.py"] == ("text/x-python", (tmp_path / "dc.py").read_bytes())
    (tmp_path / "dc.py").unlink()  # analysed elsewhere: the record is enough
    data = read_run(tmp_path / "sim.mcap")
    assert data.scenario.controller.name == "DeliveredConsensus"
    assert data.scenario.controller.kwargs == {"gain_scale": 0.5}
    np.testing.assert_array_equal(data.z, tr.z)


def test_the_scenario_served_to_a_run_carries_the_controller_source(tmp_path):
    write(tmp_path, "rec.py", RECORDING.replace("SEEN = []", "SEEN = []  # served"))
    sc = load_scenario(write(tmp_path, "s.toml", with_controller(SMALL, "rec.py:Recording")))
    reply = scenario_reply(sc)
    (tmp_path / "rec.py").unlink()  # an agent on another host has no such file
    got = scenario_from_reply(reply)
    assert got.controller.source == sc.controller.source and "# served" in got.controller.source
    assert_same_run(run_once(got), run_once(sc))


def test_sweep_runs_a_user_controller_on_the_per_agent_loop():
    """(9) from the user's file on the reference loop against the built-in on the batched
    engine: two engines, one number per cell (to rounding)."""
    kw = {"alphas": [0.0, 0.6], "bursts": [1, 3], "modes": ["predict", "none"], "runs": 2}
    builtin = load_scenario(SCENARIOS / "formation-wedge.toml").with_overrides(steps=60)
    user = load_scenario(SCENARIOS / "wedge-controller-paper.toml").with_overrides(steps=60)
    want, got = sweep_grid(builtin, **kw), sweep_grid(user, **kw)
    for mode in kw["modes"]:
        np.testing.assert_allclose(
            got["modes"][mode]["noise_floor"], want["modes"][mode]["noise_floor"], rtol=1e-9
        )
    assert got["modes"]["none"]["noise_floor"][1][1] > got["modes"]["none"]["noise_floor"][0][0]
    with pytest.raises(ValueError, match="per-agent loop, absolute only"):
        sweep_grid(user, **kw, frame="leader")


@pytest.mark.slow
def test_compare_puts_controllers_under_one_attack_in_one_table(tmp_path, capsys):
    shipped = ["wedge-controller-paper", "wedge-controller-consensus", "wedge-controller-triggered"]
    record = tmp_path / "builtin.mcap"
    record_run(load_scenario(SCENARIOS / "formation-wedge.toml").with_overrides(steps=60), record)
    args = ["compare", *shipped, str(record), "--steps", "60", "--out", str(tmp_path / "recs")]
    assert cli.main([*args, "--json"]) == 0
    runs = json.loads(capsys.readouterr().out)["runs"]
    assert [r["controller"] for r in runs] == [
        "PaperProtocol()",
        "DeliveredConsensus(gain_scale=1.0)",
        "EventTriggered(threshold=0.3, u_max=2.0)",
        "(9) built-in",
    ]
    assert len({json.dumps(r["per_agent"]["3"]["attack_rate"]) for r in runs}) == 1  # one attack
    assert runs[0]["ms_consensus_error"] == runs[3]["ms_consensus_error"]  # (9) is (9)
    assert runs[1]["ms_consensus_error"] != runs[0]["ms_consensus_error"]
    assert sorted(p.name for p in (tmp_path / "recs").iterdir()) == [
        f"{s}.mcap" for s in sorted(shipped)
    ]
    # --attack: every scenario gets that file's [attack]; the table names the controllers
    hostile = SCENARIOS / "wedge-hostile-network.toml"
    assert cli.main(["compare", *shipped[:2], "--attack", str(hostile), "--steps", "60"]) == 0
    table = capsys.readouterr().out
    assert "controller" in table and "DeliveredConsensus" in table and "PaperProtocol" in table
    want = record_run(
        compare_cmd.with_attack(load_scenario(shipped[0]), hostile).with_overrides(steps=60),
        tmp_path / "hostile.mcap",
    )
    assert want.attacked.any() and read_run(tmp_path / "hostile.mcap").scenario.attack.markov
    assert cli.main(["compare", shipped[0]]) == 2
    assert "at least two" in capsys.readouterr().err
    assert cli.main(["compare", str(record), str(record), "--attack", str(hostile)]) == 2
    assert "every input is a record" in capsys.readouterr().err
    calm = write(tmp_path, "calm.toml", SMALL[: SMALL.index("[attack]")])
    assert cli.main(["compare", *shipped[:2], "--attack", str(calm)]) == 2
    assert "calm.toml: has no [attack] table" in capsys.readouterr().err


def test_the_dashboard_names_the_controller_and_what_theorem_1_covers():
    sc = load_scenario(SCENARIOS / "wedge-controller-triggered.toml")
    assert describe(sc.controller) == "EventTriggered(threshold=0.3, u_max=2.0)"
    assert describe(None) == "(9) built-in"
    verdict = theorem1_verdict(sc)
    assert verdict.startswith("holds (rho(A_x) ")
    assert verdict.endswith(" for the built-in (9), not for EventTriggered")
    assert "for the built-in" not in theorem1_verdict(load_scenario("formation-wedge"))


@pytest.mark.slow
def test_check_says_theorem_1_covers_the_built_in_protocol_only(capsys):
    assert cli.main(["check", "wedge-controller-consensus", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["covers"]
    assert got == "built-in protocol (9) with the file's gains, not DeliveredConsensus"
    assert cli.main(["check", "formation-wedge", "--json"]) == 0
    assert (
        json.loads(capsys.readouterr().out)["covers"]
        == "built-in protocol (9) with the file's gains"
    )


def test_event_triggered_counts_its_triggers_and_saturates():
    sc = load_scenario(SCENARIOS / "wedge-controller-triggered.toml")
    ctx = AgentCore(sc, 3).controller.ctx  # agent 3 hears agent 2 only, weight 1
    ctl = sc.controller.cls(ctx, threshold=0.3, u_max=2.0)
    G, f3, f2 = ctx.gain, ctx.offset, sc.agents[2].offset
    u0 = np.zeros(2)

    def obs(k, x_hat_2):
        view = testudo.NeighbourView(2, 1.0, f2, np.array(x_hat_2), 0, True, False)
        return testudo.Observation(k, np.array(f3, dtype=float), u0, (view,))

    # agent 3 sits at its offset; agent 2 at f2 + d: (9) gives G d
    d1 = np.array([0.01, 0.0, 0.02, 0.0])
    u1 = ctl.control(obs(0, f2 + d1))
    np.testing.assert_allclose(u1, G @ d1)
    d2 = d1 + np.array([0.0, 0.0, 0.05, 0.0])  # G moves by 0.25 < 0.3: held
    np.testing.assert_array_equal(ctl.control(obs(1, f2 + d2)), u1)
    assert ctl.triggers == 1
    d3 = np.array([1.0, -1.0, 0.0, 0.0])  # G d3 = (3.9, -3.9): a trigger, clipped at 2
    np.testing.assert_array_equal(ctl.control(obs(2, f2 + d3)), [2.0, -2.0])
    assert ctl.triggers == 2


def test_a_packet_the_detector_rejects_is_not_delivered_to_the_controller(tmp_path):
    write(tmp_path, "rec.py", RECORDING.replace("SEEN = []", "SEEN = []  # detector"))
    wedge = (SCENARIOS / "formation-wedge.toml").read_text()
    bias = "\n[[attack.inject]]\nsenders = [0]\nstart = 100\nvalue = [1.0, -1.0, 0.0, 0.0]\n"
    seen = {}
    for name, extra in (("plain", ""), ("guarded", 'detector = "chi2"\nfalse_alarm = 0.01\n')):
        text = wedge + bias + f'\n[protocol]\ncontroller = "rec.py:Recording"\n{extra}'
        sc = parse_scenario(text, str(tmp_path / f"{name}.toml")).with_overrides(steps=140)
        module = sys.modules[sc.controller.cls.__module__]
        module.SEEN.clear()
        tr = run_once(sc)
        views = [o.neighbours[0] for agent, o in module.SEEN if agent == 1]  # 1 hears 0
        seen[name] = np.array([v.delivered for v in views])
        free = ~tr.attacked[:, 1]  # steps the DoS leaves agent 1 alone
    np.testing.assert_array_equal(seen["plain"], free)  # without a detector: the DoS alone
    before = seen["guarded"][:100]
    assert not (before & ~free[:100]).any()  # never delivered through the DoS
    assert (free[:100] & ~before).sum() <= 5  # before the bias: a few false alarms only (1%)
    late = free[100:]
    assert seen["guarded"][100:][late].mean() < 0.2 < seen["plain"][100:][late].mean()
